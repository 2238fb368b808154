"""`quadnav sweep`: seeds trained and tested, figures over seeds, and a resume that redoes
nothing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from support.procs import processes_mentioning

pytestmark = pytest.mark.slow


def sweep(out: Path, *extra: str, fields: str = "checkpoint_every = 6\nhard_fraction = 0.5\n"
          "per_alpha = 0.6\n", cwd: Path | None = None) -> subprocess.CompletedProcess:
    override = (cwd or Path()) / out.parent / "override.toml"
    override.write_text("flights = 6\n" + fields)
    splits = [] if "--split" in extra else ["--split", "test", "--split", "test-hard"]
    try:
        return subprocess.run(
            [str(Path(sys.executable).parent / "quadnav"), "sweep", "--preset", "smoke",
             "--config", str(override), "--flights", "6", "--workers", "1", "--out", str(out),
             *splits, *(["--seeds", "2"] if "--seeds" not in extra else []), *extra],
            capture_output=True, text=True, timeout=400, cwd=cwd)
    finally:
        for pid in (leftovers := processes_mentioning(str(out))):
            os.kill(pid, 9)  # never leave one behind, even when an assertion fails
        assert leftovers == []


def test_sweep_trains_each_seed_tests_both_splits_and_resumes(tmp_path):
    out = tmp_path / "sweep"
    done = sweep(out, "--precision", "fp32", "--trace")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    summary = json.loads((out / "sweep.json").read_text())
    assert [s["seed"] for s in summary["seeds"]] == [0, 1]
    assert summary["config_fields"]["hard_fraction"] == 0.5
    assert summary["precision"] == "fp32"
    for seed in summary["seeds"]:
        log = (out / f"seed-{seed['seed']}" / "logs" / "learner.log").read_text()
        assert "training on cpu in fp32" in log  # the learner was told
        assert seed["flights"] >= 6 and seed["env_steps"] > 0 and seed["train_s"] > 0
        assert isinstance(seed["updates"], int)
        # the record names the checkpoint within the seed's directory, wherever that is
        assert Path(seed["checkpoint"]).parent == Path("checkpoints")
        assert (out / f"seed-{seed['seed']}" / seed["checkpoint"]).is_file()
        assert not (out / f"seed-{seed['seed']}" / "replay").exists()  # deleted once trained
        for split in ("test", "test-hard"):
            report = json.loads((out / f"seed-{seed['seed']}" / f"eval-{split}" /
                                 "report.json").read_text())
            (e,) = report["evaluations"]
            assert (e["split"], e["flights"]) == (split, 6)
            assert seed[split]["collision_rate"] == e["collision_rate"]
            traced = (out / f"seed-{seed['seed']}" / f"eval-{split}" / "traces" /
                      Path(seed["checkpoint"]).with_suffix(".jsonl").name)
            assert len(traced.read_text().splitlines()) == 6  # one line per test flight
    collisions = [s["test"]["collision_rate"] for s in summary["seeds"]]
    over = summary["over_seeds"]["test"]["collision_rate"]
    assert over["mean"] == pytest.approx(sum(collisions) / 2)
    assert over["ci95"] == [min(collisions), max(collisions)]  # 2 runs: all resamples' span
    lower = min(range(2), key=lambda i: (collisions[i], i))
    assert summary["median_seed"] == lower
    md = (out / "sweep.md").read_text()
    assert f"Median seed (median collision rate on the test split): **{lower}**" in md
    assert "test-hard" in md and "IQM" in md
    # again: nothing is trained or flown again, the same summary comes out
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()
              and p.name != "sweep.json" and p.name != "sweep.md"}
    again = sweep(out, "--precision", "fp32")
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert json.loads((out / "sweep.json").read_text()) == summary
    # a record from before an option existed resumes: it trained with the option's default
    record_file = out / "seed-0" / "trained.json"
    record = json.loads(record_file.read_text())
    del record["trained_with"]["config_fields"]["policy_ema"]
    record_file.write_text(json.dumps(record))
    stamps[record_file] = record_file.stat().st_mtime_ns
    again = sweep(out, "--precision", "fp32")
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    # moved, and run from another directory with a relative --out: still nothing redone
    moved = tmp_path / "elsewhere" / f"sweep-{tmp_path.name}"  # a name no other process has
    moved.parent.mkdir()
    out.rename(moved)
    stamps = {moved / p.relative_to(out): t for p, t in stamps.items()}
    again = sweep(Path(moved.name), "--precision", "fp32", cwd=moved.parent)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert json.loads((moved / "sweep.json").read_text())["over_seeds"] == summary["over_seeds"]
    out = moved
    # a resume with other training inputs stops before training anything
    other = sweep(out, "--precision", "bf16")
    assert other.returncode == 1
    assert "seed 0" in other.stderr and "precision 'fp32', now 'bf16'" in other.stderr
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_sweep_select_tests_the_checkpoint_with_the_most_validation_successes(tmp_path):
    """... over both training splits, and `--curves` tests every periodic checkpoint too,
    and draws them."""
    out = tmp_path / "sweep"
    done = sweep(out, "--seeds", "1", "--split", "test", "--select", "4", "--select-split",
                 "train", "--select-split", "train-hard", "--curves", "--keep-replay",
                 fields="checkpoint_every = 3\n")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    (record,) = json.loads((out / "sweep.json").read_text())["seeds"]
    saved = sorted(str(p.resolve()) for p in (out / "seed-0" / "checkpoints").glob("*.pt"))
    assert [p.name for p in (out / "seed-0" / "replay").iterdir()] == ["flights-000006.pt"]
    score: dict[str, list[float]] = {}
    for split, folder in (("train", "eval-validation"),
                          ("train-hard", "eval-validation-train-hard")):
        flown = json.loads((out / "seed-0" / folder / "report.json").read_text())["evaluations"]
        assert sorted(e["checkpoint"] for e in flown) == saved and len(saved) >= 2
        assert {(e["split"], e["seed"], e["flights"]) for e in flown} == {(split, 1, 4)}
        for e in flown:
            was = score.setdefault(e["checkpoint"], [0.0, 0.0, e["flights_trained"]])
            was[0] += e["success_rate"]
            was[1] -= e["collision_rate"]
    best = max(score, key=lambda path: tuple(score[path]))
    assert record["tested"] == f"checkpoints/{Path(best).name}"
    assert {v["split"] for v in record["validation"]} == {"train", "train-hard"}
    tests = json.loads((out / "seed-0" / "eval-test" / "report.json").read_text())["evaluations"]
    by_name = {Path(e["checkpoint"]).name: e for e in tests}
    tested = by_name[Path(best).name]
    assert (tested["checkpoint"], tested["seed"], tested["flights"]) == (best, 0, 6)
    assert record["test"]["collision_rate"] == tested["collision_rate"]
    assert ("most successes in 4 validation flights on the train and train-hard splits each"
            in (out / "sweep.md").read_text())
    # the curves: the checkpoints of flights 3 and 6, each flown once, in the tests' report
    assert {"flights-000003.pt", "flights-000006.pt"} <= set(by_name)
    assert len(by_name) == len(tests) and {e["flights"] for e in tests} == {6}
    points = json.loads((out / "sweep.json").read_text())["curves"]["points"]
    assert [(c["flights_trained"], c["runs"]) for c in points] == [(3, 1), (6, 1)]
    for c in points:
        flown = by_name[f"flights-{c['flights_trained']:06d}.pt"]
        assert c["collision_rate"]["mean"] == flown["collision_rate"]
    assert (out / "compare_collision.png").read_bytes()[:4] == b"\x89PNG"


def test_sweep_ensemble_tests_each_final_checkpoint_with_the_ones_before_it(tmp_path, capsys):
    from evaluator import compare

    out = tmp_path / "sweep"
    done = sweep(out, "--seeds", "1", "--split", "test", "--ensemble", "2",
                 fields="checkpoint_every = 3\n")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert not (out / "sweep.json").exists()  # a sweep of the finals keeps its own
    (record,) = json.loads((out / "sweep-ensemble2.json").read_text())["seeds"]
    assert record["tested"] == "checkpoints/flights-000006.pt#ensemble-2"
    (flown,) = json.loads((out / "seed-0" / "eval-test" / "report.json").read_text())[
        "evaluations"]
    assert flown["checkpoint"] == str((out / "seed-0" / record["tested"]).resolve())
    assert record["test"]["collision_rate"] == flown["collision_rate"]
    assert "the final checkpoint with the 1 before it, as one network" in (
        out / "sweep-ensemble2.md").read_text()
    assert compare.main(["--run", f"e={out / 'sweep-ensemble2.json'}", "--tested",
                         "--out", str(tmp_path / "fig")]) == 0
    assert f"| e | {record['flights']} | 1 |" in capsys.readouterr().out
    refused = sweep(out, "--seeds", "1", "--split", "test", "--ensemble", "2", "--select", "2",
                    fields="checkpoint_every = 3\n")
    assert refused.returncode == 2 and "does not go with --select" in refused.stderr


def test_sweep_bad_input_is_one_line(tmp_path):
    quadnav = str(Path(sys.executable).parent / "quadnav")
    for args, text in ((["--seeds", "1,1"], "distinct seeds"),
                       (["--seeds", "0"], "--seeds"),
                       (["--config", str(tmp_path / "none.toml")], "cannot read config")):
        done = subprocess.run([quadnav, "sweep", "--out", str(tmp_path / "s"), *args],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and text in done.stderr, done.stderr
        assert not (tmp_path / "s").exists()


def test_sigusr1_lets_the_seed_under_way_finish_and_starts_no_other(tmp_path):
    out = tmp_path / "sweep"
    (tmp_path / "override.toml").write_text("flights = 6\ncheckpoint_every = 6\n")
    proc = subprocess.Popen(
        [str(Path(sys.executable).parent / "quadnav"), "sweep", "--preset", "smoke",
         "--config", str(tmp_path / "override.toml"), "--flights", "4", "--workers", "1",
         "--split", "test", "--seeds", "3", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout.readline().startswith("sweep: seed 0 (1/3)")
        proc.send_signal(signal.SIGUSR1)  # while seed 0 trains
        stdout, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, stdout[-3000:]
    finally:
        proc.kill()
        for pid in processes_mentioning(str(out)):
            os.kill(pid, 9)
    assert "no further seed will start" in stdout
    assert "stopped as asked after 1 of 3 seeds; the same command goes on with seed 1" in stdout
    summary = json.loads((out / "sweep.json").read_text())
    assert [s["seed"] for s in summary["seeds"]] == [0]  # trained and tested
    assert summary["flights"] == 4 and "collision_rate" in summary["seeds"][0]["test"]
    assert not (out / "seed-1").exists()
