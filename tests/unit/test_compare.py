"""`python -m evaluator.compare`: runs side by side, mean and bootstrap interval over seeds."""

from __future__ import annotations

import dataclasses

from support.evaluations import an_evaluation

from evaluator import compare
from evaluator.metrics import Evaluation
from evaluator.report import write_report


def evaluation(flights_trained: int, collision: float, seed: int = 0, flights: int = 1000,
               checkpoint: str | None = None) -> Evaluation:
    return an_evaluation(checkpoint or f"run/checkpoints/flights-{flights_trained:06d}.pt",
                         flights_trained, collision, seed=seed, flights=flights,
                         steps_mean=30.0, reward_per_step_stderr=0.01)


def test_two_seeds_give_mean_and_interval_and_baselines_a_line(tmp_path, capsys):
    for name, rates in (("a", (0.5, 0.2)), ("b", (0.3, 0.1))):
        write_report(tmp_path / name, [evaluation(100, rates[0]), evaluation(200, rates[1])])
    write_report(tmp_path / "nav", [evaluation(0, 1.0, checkpoint="baseline:navigator")])
    code = compare.main(["--run", f"improved={tmp_path / 'a'}", "--run",
                         f"improved={tmp_path / 'b'}", "--baseline",
                         f"navigator={tmp_path / 'nav'}", "--out", str(tmp_path / "fig")])
    assert code == 0
    out = capsys.readouterr().out
    assert "| improved | 100 | 2 | 40.0 [30.0, 50.0] |" in out
    assert "| improved | 200 | 2 | 15.0 [10.0, 20.0] |" in out
    assert "| navigator | 0 | 1 | 100.0 |" in out
    for name in ("compare_collision.png", "compare_reward_per_step.png", "compare_runs.png"):
        assert (tmp_path / "fig" / name).read_bytes()[:4] == b"\x89PNG"


def test_the_runs_figure_takes_each_run_at_the_last_checkpoint_all_have(tmp_path, capsys):
    runs = [[evaluation(100, 0.5), evaluation(200, 0.2), evaluation(201, 0.1)],
            [evaluation(100, 0.3), evaluation(200, 0.1)]]
    assert compare.last_common(runs, "collision_rate") == (200, [0.2, 0.1])
    # one run per label: no runs figure
    write_report(tmp_path / "a", [evaluation(100, 0.5)])
    assert compare.main(["--run", f"a={tmp_path / 'a'}", "--out", str(tmp_path / "one")]) == 0
    assert not (tmp_path / "one" / "compare_runs.png").exists()
    # runs of one label that share no checkpoint: a clear error, not a traceback
    write_report(tmp_path / "b", [evaluation(200, 0.5)])
    assert compare.main(["--run", f"x={tmp_path / 'a'}", "--run", f"x={tmp_path / 'b'}",
                         "--out", str(tmp_path / "two")]) == 2
    assert "x: the runs have no checkpoint in common" in capsys.readouterr().err


def test_different_protocols_are_refused(tmp_path, capsys):
    write_report(tmp_path / "a", [evaluation(100, 0.5)])
    write_report(tmp_path / "b", [evaluation(100, 0.5, flights=200)])
    code = compare.main(["--run", f"x={tmp_path / 'a'}", "--run", f"y={tmp_path / 'b'}",
                         "--out", str(tmp_path)])
    assert code == 2
    assert "protocol" in capsys.readouterr().err
    # a scene file's flights are not the test split's, whatever the other keys say
    write_report(tmp_path / "c", [dataclasses.replace(evaluation(100, 0.5), scene="street.json")])
    code = compare.main(["--run", f"x={tmp_path / 'a'}", "--run", f"y={tmp_path / 'c'}",
                         "--out", str(tmp_path)])
    assert code == 2
    assert "street.json" in capsys.readouterr().err


def test_a_directory_without_a_report_is_an_error(tmp_path, capsys):
    assert compare.main(["--run", f"x={tmp_path}", "--out", str(tmp_path)]) == 2
    assert "no report.json" in capsys.readouterr().err


def test_figures_draw_only_the_checkpoints_every_run_has():
    """A run's final checkpoint a flight past the others' is a row of the table, not a
    point of the band (whose interval would be over one run)."""
    runs = [[evaluation(100, 0.5), evaluation(200, 0.2), evaluation(201, 0.1)],
            [evaluation(100, 0.3), evaluation(200, 0.1)]]
    assert compare.by_flights(runs, "collision_rate") == {100: [0.5, 0.3], 200: [0.2, 0.1],
                                                          201: [0.1]}
    assert compare.by_flights(runs, "collision_rate", complete=True) == {100: [0.5, 0.3],
                                                                        200: [0.2, 0.1]}


def test_a_sweep_directory_is_its_seeds_and_labels_are_compared_with_the_first(tmp_path,
                                                                               capsys):
    for seed, rate in ((0, 0.10), (1, 0.20), (10, 0.30)):
        write_report(tmp_path / "sweep" / f"seed-{seed}" / "eval-test", [evaluation(300, rate)])
    write_report(tmp_path / "sweep" / "seed-0" / "eval-test-hard", [evaluation(300, 0.9)])
    assert compare.run_dirs(tmp_path / "sweep") == [
        tmp_path / "sweep" / f"seed-{s}" / "eval-test" for s in (0, 1, 10)]
    write_report(tmp_path / "other", [evaluation(300, 0.05)])
    code = compare.main(["--run", f"sweep={tmp_path / 'sweep'}", "--run",
                         f"other={tmp_path / 'other'}", "--out", str(tmp_path / "fig")])
    assert code == 0
    out = capsys.readouterr().out
    assert "| sweep | 300 | 3 | 20.0 [10.0, 30.0] |" in out
    # one run against three: the difference's interval is the three's resampled mean's
    assert "| other − sweep | 300 | -15.0 [-25.0, -5.0] |" in out


def test_paired_runs_are_compared_run_by_run(tmp_path, capsys):
    args = []
    for seed, rate in enumerate((0.05, 0.40, 0.20)):
        write_report(tmp_path / f"final-{seed}", [evaluation(300, rate)])
        write_report(tmp_path / f"ensemble-{seed}", [evaluation(300, rate - 0.02)])
        args += ["--run", f"final={tmp_path / f'final-{seed}'}"]
    ensembles = [f"ensemble={tmp_path / f'ensemble-{s}'}" for s in range(3)]
    out = tmp_path / "fig"
    assert compare.main([*args, *(a for e in ensembles for a in ("--run", e)), "--paired",
                         "--out", str(out)]) == 0
    assert "| ensemble − final | 300 | -2.0 [-2.0, -2.0] |" in capsys.readouterr().out
    # unpaired, the same runs give an interval as wide as the runs are apart
    assert compare.main([*args, *(a for e in ensembles for a in ("--run", e)),
                         "--out", str(out)]) == 0
    assert "| ensemble − final | 300 | -2.0 [-2.0, -2.0] |" not in capsys.readouterr().out
    assert compare.main([*args, "--run", ensembles[0], "--paired", "--out", str(out)]) == 2
    assert "--paired: ensemble has 1 runs, final 3" in capsys.readouterr().err


def test_tested_compares_the_checkpoint_each_seed_of_a_sweep_was_tested_with(tmp_path, capsys):
    """`--select` chose 200 for seed 0; seed 1 was tested at its final 300: both are the
    sweep's 300-flight runs, against a sweep of final checkpoints."""
    import json

    for name, seeds in (("select", {0: (200, 0.1), 1: (300, 0.3)}),
                        ("final", {0: (300, 0.4), 1: (300, 0.6)})):
        records = []
        for seed, (tested, rate) in seeds.items():
            # every seed flew both of its checkpoints; only the tested one counts
            write_report(tmp_path / name / f"seed-{seed}" / "eval-test",
                         [evaluation(200, rate if tested == 200 else 0.9),
                          evaluation(300, rate if tested == 300 else 0.9)])
            records.append({"seed": seed, "flights": 300,
                            "checkpoint": "checkpoints/flights-000300.pt",
                            **({"tested": "checkpoints/flights-000200.pt"} if tested == 200
                               else {})})
        (tmp_path / name / "sweep.json").write_text(json.dumps({"seeds": records}))
    runs = compare.tested_runs(tmp_path / "select")
    assert [(r[0].flights_trained, r[0].collision_rate) for r in runs] == [(300, 0.1), (300, 0.3)]
    assert compare.tested_runs(tmp_path / "select" / "sweep.json") == runs  # a summary file
    code = compare.main(["--tested", "--run", f"final={tmp_path / 'final'}", "--run",
                         f"select={tmp_path / 'select'}", "--out", str(tmp_path / "fig")])
    assert code == 0
    out = capsys.readouterr().out
    assert "| select | 300 | 2 | 20.0 [10.0, 30.0] |" in out
    assert "| select − final | 300 | -30.0" in out
    # a directory that is no finished sweep is an error, not a traceback
    assert compare.main(["--tested", "--run", f"x={tmp_path / 'select' / 'seed-0'}"]) == 2
    assert "not a finished sweep's summary" in capsys.readouterr().err
