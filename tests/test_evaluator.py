"""The evaluator: metrics maths, reproducible flights across workers, reports, clear failures."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch
from conftest import BIN

from evaluator import main as cli_main
from evaluator import report
from evaluator.metrics import FlightResult, compute_metrics
from evaluator.policy import baseline, from_checkpoint
from evaluator.protocol import (
    EvaluationInterrupted,
    FlightSettings,
    chunks,
    flight_seeds,
    fly,
    run_flights,
)
from learner.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

SPEC_KEYS = {"checkpoint", "flights_trained", "flights", "split", "collision_rate",
             "success_rate", "timeout_rate", "reward_per_step_mean", "reward_per_step_stderr",
             "steps_mean", "seed"}
FAST = FlightSettings(camera="fast", max_steps=40)


# --- the maths (pure functions) -------------------------------------------------------------

def test_metrics_of_hand_made_flights():
    flights = [FlightResult(0, "collision", 2, -48.0),  # -24 per step
               FlightResult(1, "goal", 4, 8.0),  # 2
               FlightResult(2, "timeout", 5, 5.0),  # 1
               FlightResult(3, "goal", 10, 10.0)]  # 1
    m = compute_metrics(flights)
    assert (m["collision_rate"], m["success_rate"], m["timeout_rate"]) == (0.25, 0.5, 0.25)
    assert m["reward_per_step_mean"] == -5.0  # (-24 + 2 + 1 + 1) / 4
    # deviations -19, 7, 6, 6: squares sum 482; var (ddof 1) 482/3; SE sqrt(482/3)/sqrt(4)
    assert m["reward_per_step_stderr"] == pytest.approx(math.sqrt(482 / 3) / 2)
    assert m["reward_per_step_stderr"] == pytest.approx(6.337717, abs=1e-6)
    assert m["steps_mean"] == 5.25


def test_metrics_of_one_flight_and_bad_input():
    m = compute_metrics([FlightResult(0, "goal", 4, 6.0)])
    assert m["reward_per_step_stderr"] == 0.0 and m["reward_per_step_mean"] == 1.5
    with pytest.raises(ValueError):
        compute_metrics([])
    with pytest.raises(ValueError):
        FlightResult(0, "crash", 1, 0.0)
    with pytest.raises(ValueError):
        FlightResult(0, "goal", 0, 0.0)


def test_flight_seeds_depend_on_seed_and_index_only():
    assert flight_seeds(0, 5)[0] == flight_seeds(0, 5)[0]
    assert flight_seeds(0, 5)[1].random() == flight_seeds(0, 5)[1].random()
    assert len({flight_seeds(s, i)[0] for s in range(3) for i in range(50)}) == 150
    covered = [i for c in chunks(1000, 2) for i in c]
    assert covered == list(range(1000)) and max(len(c) for c in chunks(1000, 2)) <= 10
    assert [list(c) for c in chunks(3, 8)] == [[0], [1], [2]]


# --- the flights ------------------------------------------------------------------------------

def test_two_workers_give_exactly_the_numbers_of_one():
    policy = baseline("untrained", seed=0)  # collides on some flights, reaches the goal on others
    settings = FlightSettings(camera="fast", max_steps=40, epsilon=0.1, seed=3)
    one = run_flights(policy, settings, 12, workers=1, progress=False)
    two = run_flights(policy, settings, 12, workers=2, progress=False)
    assert one == two
    assert [r.index for r in two] == list(range(12))
    assert len({r.outcome for r in one}) > 1, "a test that cannot tell outcomes apart"
    other_seed = run_flights(policy, FlightSettings(camera="fast", max_steps=40, seed=4), 12,
                             progress=False)
    assert other_seed != one


@pytest.fixture
def one_torch_thread():
    """As in a worker; a 2-thread forward pass on a busy 2-core machine is ~20x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_a_flight_does_not_depend_on_the_flights_before_it(tmp_path, one_torch_thread):
    """What makes any split across workers exact: here on one fixed scene, whose world the env
    reuses between flights (procedural places are rebuilt at every reset)."""
    from common.env import QuadNavEnv

    scene = {"version": 1, "goal": [30.0, 0.0, 2.0], "start": {"y_std": 3.0},
             "obstacles": [{"kind": "column", "center": [12.0, 0.0], "radius": 0.4}],
             "houses": [{"center": [10.0, 16.0], "size": [8.0, 8.0, 6.0]}]}
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    settings = FlightSettings(scene=str(tmp_path / "scene.json"), camera="fast", max_steps=40,
                              epsilon=0.3)
    model = baseline("untrained").network()
    envs = [QuadNavEnv(scene=settings.scene, camera="fast", max_steps=40) for _ in range(2)]
    try:
        in_order = [fly(envs[0], model, settings, i) for i in range(4)]
        shuffled = {i: fly(envs[1], model, settings, i) for i in (3, 1, 0, 2)}
    finally:
        for env in envs:
            env.close()
    assert in_order == [shuffled[i] for i in range(4)]


def test_a_set_stop_event_abandons_the_flights():
    stop = threading.Event()
    stop.set()
    with pytest.raises(EvaluationInterrupted):
        run_flights(baseline("navigator"), FAST, 5, stop=stop, progress=False)


def test_navigator_baseline_collides_on_the_test_split():
    results = run_flights(baseline("navigator"), FAST, 8, progress=False)
    assert sum(r.outcome == "collision" for r in results) >= 6  # README: 100 % on 200 flights


def test_untrained_baseline_is_the_same_network_every_time():
    a, b = baseline("untrained", seed=1), baseline("untrained", seed=1)
    assert all(np.array_equal(a.weights[k], b.weights[k]) for k in a.weights)
    other = baseline("untrained", seed=2)
    assert not np.array_equal(a.weights["fc2.weight"], other.weights["fc2.weight"])
    assert baseline("navigator").network() is None


def test_checkpoint_policy_keeps_its_training_settings(smoke_run_dir):
    path = smoke_run_dir / "checkpoints" / "flights-000003.pt"
    policy = from_checkpoint(path)
    assert policy.flights_trained == 3 and policy.name == str(path.resolve())
    assert (policy.camera, policy.max_steps) == ("fast", 40)  # the smoke preset's
    assert policy.weights_version >= 1
    assert cli_main.EvalOptions().settings_for(policy).camera == "fast"
    assert cli_main.EvalOptions(camera="default").settings_for(policy).camera == "default"


def test_an_exported_policy_flies_like_its_checkpoint_and_cannot_resume(smoke_run_dir,
                                                                         tmp_path):
    from learner import checkpoint as ckpt

    full = smoke_run_dir / "checkpoints" / "flights-000003.pt"
    run = tmp_path / "run"
    exported = ckpt.checkpoint_path(run, 3)
    assert ckpt.main(["export", str(full), str(exported)]) == 0
    assert exported.stat().st_size < 0.4 * full.stat().st_size  # no target, no Adam state
    a, b = from_checkpoint(full), from_checkpoint(exported)
    assert (b.flights_trained, b.camera, b.max_steps, b.weights_version) == (
        a.flights_trained, a.camera, a.max_steps, a.weights_version)
    assert all(np.array_equal(a.weights[k], b.weights[k]) for k in a.weights)
    with pytest.raises(CheckpointError, match="cannot resume training"):
        ckpt.resume_state(exported)
    assert ckpt.main(["export", str(tmp_path / "nope.pt"), str(tmp_path / "x.pt")]) == 2


# --- bad checkpoints: CheckpointError naming the file, exit 2 in one line ----------------------

def _bad_checkpoints(smoke_run_dir, tmp_path):
    good = smoke_run_dir / "checkpoints" / "flights-000003.pt"
    data = good.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 3])
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    state = load_checkpoint(good)
    state["online"]["fc1.weight"] = torch.zeros(512, 100)
    save_checkpoint(tmp_path / "wrong-shape.pt", state)
    state = load_checkpoint(good)
    del state["online"]["fc2.bias"]
    save_checkpoint(tmp_path / "missing-tensor.pt", state)
    state = load_checkpoint(good)
    state["online"]["conv1.bias"][0] = float("nan")
    save_checkpoint(tmp_path / "nan.pt", state)
    return ["missing.pt", "truncated.pt", "random.pt", "wrong-shape.pt", "missing-tensor.pt",
            "nan.pt"]


def test_bad_checkpoints_are_refused_naming_the_file(smoke_run_dir, tmp_path, capsys):
    for name in _bad_checkpoints(smoke_run_dir, tmp_path):
        with pytest.raises(CheckpointError, match=name):
            from_checkpoint(tmp_path / name)
        with pytest.raises(SystemExit) as exit_info:
            cli_main.main(["--ckpt", str(tmp_path / name), "--flights", "2"])
        assert exit_info.value.code == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and name in err[0] and err[0].startswith("evaluator: error:"), err


def test_command_exits_2_with_one_line_and_no_traceback(smoke_run_dir, tmp_path):
    _bad_checkpoints(smoke_run_dir, tmp_path)
    (tmp_path / "empty-run").mkdir()
    cases = {"truncated.pt": "truncated.pt", "wrong-shape.pt": "does not match QNetwork",
             "empty-run": "no checkpoints in"}
    procs = {name: subprocess.Popen([str(BIN / "evaluator"), "--ckpt", str(tmp_path / name)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name in cases}  # in parallel: each pays the interpreter's start-up
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, (name, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and cases[name] in lines[0] and "Traceback" not in err, err


@pytest.mark.parametrize("argv", [["--flights", "0", "--baseline", "navigator"],
                                  ["--workers", "0", "--baseline", "navigator"],
                                  ["--epsilon", "2", "--baseline", "navigator"],
                                  ["--seed", "-1", "--baseline", "navigator"],
                                  ["--baseline", "random"], ["--follow"], [],
                                  ["--ckpt", "x", "--baseline", "navigator"],
                                  ["--ckpt", "x", "--run-dir", "y"]])
def test_bad_flags_exit_2(argv):
    with pytest.raises(SystemExit) as exit_info:
        cli_main.parse_args(argv)
    assert exit_info.value.code == 2


def test_bad_scene_file_exits_2(tmp_path, capsys):
    (tmp_path / "scene.json").write_text("{not json")
    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--baseline", "navigator", "--scene", str(tmp_path / "scene.json")])
    assert exit_info.value.code == 2
    assert "scene.json" in capsys.readouterr().err


# --- reports ----------------------------------------------------------------------------------

def test_default_out_dirs(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    out = cli_main.default_out
    assert out(cli_main.parse_args(["--ckpt", str(run)])) == run / "eval"
    assert out(cli_main.parse_args(["--ckpt", str(run / "checkpoints")])) == run / "eval"
    ckpt = str(run / "checkpoints" / "flights-000100.pt")
    assert out(cli_main.parse_args(["--ckpt", ckpt])) == run / "eval"
    assert out(cli_main.parse_args(["--ckpt", ckpt, "--epsilon", "0.001"])) == run / "eval-eps0.001"
    assert out(cli_main.parse_args(["--ckpt", "x.pt"])).as_posix() == "eval"
    assert out(cli_main.parse_args(["--baseline", "navigator"])).as_posix() == \
        "eval/baseline-navigator"
    assert out(cli_main.parse_args(["--follow", "--run-dir", str(run)])) == run / "eval"


def _evaluation(name: str, flights_trained: int, collision: float, **protocol) -> dict:
    return {"checkpoint": name, "flights_trained": flights_trained, "flights": 10,
            "split": "test", "seed": 0, "epsilon": 0.0, "collision_rate": collision,
            "success_rate": 1 - collision, "timeout_rate": 0.0, "reward_per_step_mean": -1.0,
            "reward_per_step_stderr": 0.2, "steps_mean": 9.0, "scene": None,
            "camera": "fast", "max_steps": 40, "weights_version": 1, **protocol}


def test_merge_orders_replaces_and_keeps_one_protocol():
    a, b = _evaluation("/r/b.pt", 200, 0.5), _evaluation("/r/a.pt", 100, 0.9)
    merged = report.merge([a], b)
    assert [e["flights_trained"] for e in merged] == [100, 200]
    again = report.merge(merged, _evaluation("/r/b.pt", 200, 0.1))
    assert [e["collision_rate"] for e in again] == [0.9, 0.1]
    other = report.merge(again, _evaluation("/r/c.pt", 300, 0.0, flights=1000))
    assert [e["checkpoint"] for e in other] == ["/r/c.pt"]


def test_report_files(tmp_path):
    evaluations = [_evaluation(f"/r/checkpoints/flights-{n:06d}.pt", n, c)
                   for n, c in ((100, 0.9), (200, 0.4), (300, 0.14))]
    path = report.write_report(tmp_path, evaluations)
    data = json.loads(path.read_text())
    assert SPEC_KEYS <= set(data) and data["flights_trained"] == 300
    assert [e["flights_trained"] for e in data["evaluations"]] == [100, 200, 300]
    md = (tmp_path / "report.md").read_text()
    assert "| flights-000300.pt | 300 | 14.0 |" in md and report.FIG3 in md
    for fig in (report.FIG3, report.FIG4):
        assert (tmp_path / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report.is_evaluated(tmp_path, "/r/checkpoints/flights-000200.pt")
    assert report.is_evaluated(tmp_path, "/r/checkpoints/flights-000200.pt", weights_version=1)
    assert not report.is_evaluated(tmp_path, "/r/checkpoints/flights-000200.pt", 2)
    table = report.format_table(data["evaluations"]).splitlines()
    assert "collision %" in table[0] and "flights-000100.pt" in table[2] and len(table) == 5


def test_evaluate_a_run_directory_end_to_end(smoke_run_dir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run_dir / "checkpoints", run / "checkpoints")
    done = subprocess.run([str(BIN / "evaluator"), "--ckpt", str(run), "--flights", "8",
                           "--workers", "1", "--no-progress"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    data = json.loads((run / "eval" / "report.json").read_text())
    assert SPEC_KEYS <= set(data)
    trained = [e["flights_trained"] for e in data["evaluations"]]
    assert trained == sorted(trained) and trained[:2] == [3, 6]
    assert data["flights_trained"] == trained[-1] and data["flights"] == 8
    for e in data["evaluations"]:
        assert math.isclose(e["collision_rate"] + e["success_rate"] + e["timeout_rate"], 1.0)
        assert 0 <= e["collision_rate"] <= 1 and e["steps_mean"] >= 1
        assert (e["camera"], e["max_steps"], e["workers"]) == ("fast", 40, 1)
        assert e["flights_per_s"] > 0 and e["checkpoint"].startswith(str(run.resolve()))
    assert "flights-000003.pt" in done.stdout and "collision %" in done.stdout
    assert str(run / "eval" / "report.json") in done.stdout
    for name in ("report.md", report.FIG3, report.FIG4):
        assert (run / "eval" / name).stat().st_size > 0


def test_baseline_report(tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--baseline", "navigator", "--flights", "4", "--workers", "1",
                       "--camera", "fast", "--out", str(tmp_path), "--no-progress"])
    assert exit_info.value.code == 0
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["checkpoint"] == "baseline:navigator" and data["flights_trained"] == 0
    assert SPEC_KEYS <= set(data) and len(data["evaluations"]) == 1
    assert data["max_steps"] == 150 and data["camera"] == "fast"


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
