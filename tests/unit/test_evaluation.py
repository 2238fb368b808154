"""The evaluation record and its maths, flight seeds, reports, the command line flags."""

from __future__ import annotations

import json
import math

import pytest
from support.evaluations import REPORT_KEYS, an_evaluation

from evaluator import main as cli_main
from evaluator import report
from evaluator.metrics import Evaluation, FlightResult, compute_metrics, failures
from evaluator.protocol import chunks, flight_seeds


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


def test_why_flights_failed_counts_what_collisions_hit_and_where_timeouts_ended():
    flights = [FlightResult(0, "collision", 2, -48.0, hit="column"),
               FlightResult(1, "collision", 3, -47.0, hit="cube"),
               FlightResult(2, "collision", 3, -47.0, hit="column"),
               FlightResult(3, "timeout", 150, 5.0, height_above_goal_m=4.0),
               FlightResult(4, "timeout", 150, 5.0, height_above_goal_m=3.0),
               FlightResult(5, "goal", 10, 10.0, height_above_goal_m=1.0),
               FlightResult(6, "collision", 3, -47.0),  # what it hit is not known
               FlightResult(7, "goal", 10, 10.0)]
    f = failures(flights)
    assert f["collision_by_hit"] == {"column": 0.25, "cube": 0.125, "unknown": 0.125}
    assert list(f["collision_by_hit"]) == ["column", "cube", "unknown"]  # largest first
    assert f["timeout_height_m"] == 3.5
    assert failures([FlightResult(0, "goal", 4, 6.0)]) == {"collision_by_hit": {},
                                                           "timeout_height_m": None}
    with pytest.raises(ValueError, match="only a collision"):
        FlightResult(0, "goal", 4, 6.0, hit="cube")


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


@pytest.mark.parametrize("argv", [["--flights", "0", "--baseline", "navigator"],
                                  ["--workers", "0", "--baseline", "navigator"],
                                  ["--epsilon", "2", "--baseline", "navigator"],
                                  ["--seed", "-1", "--baseline", "navigator"],
                                  ["--baseline", "random"], ["--follow"], [],
                                  ["--ckpt", "x", "--baseline", "navigator"],
                                  ["--ckpt", "x", "--run-dir", "y"],
                                  ["--baseline", "navigator", "--ensemble", "2"],
                                  ["--ckpt", "x", "--ensemble", "0"],
                                  ["--baseline", "navigator", "--pessimism", "1"],
                                  ["--ckpt", "x", "--pessimism", "0"],
                                  ["--ckpt", "x", "--pessimism", "nan"]])
def test_bad_flags_exit_2(argv):
    with pytest.raises(SystemExit) as exit_info:
        cli_main.parse_args(argv)
    assert exit_info.value.code == 2


def test_default_out_dirs(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    out = cli_main.default_out
    assert out(cli_main.parse_args(["--ckpt", str(run)])) == run / "eval"
    assert out(cli_main.parse_args(["--ckpt", str(run / "checkpoints")])) == run / "eval"
    ckpt = str(run / "checkpoints" / "flights-000100.pt")
    assert out(cli_main.parse_args(["--ckpt", ckpt])) == run / "eval"
    assert out(cli_main.parse_args(["--ckpt", ckpt, "--epsilon", "0.001"])) == run / "eval-eps0.001"
    assert out(cli_main.parse_args(["--ckpt", ckpt, "--ensemble", "4"])) == run / "eval-ensemble4"
    assert out(cli_main.parse_args(["--ckpt", ckpt, "--split", "test-hard", "--pessimism", "1"])
               ) == run / "eval-test-hard-pessimism1"
    optimistic = cli_main.parse_args(["--ckpt", ckpt, "--pessimism", "-1"])
    assert out(optimistic) == run / "eval-pessimism-1"
    assert out(cli_main.parse_args(["--ckpt", "x.pt"])).as_posix() == "eval"
    assert out(cli_main.parse_args(["--baseline", "navigator"])).as_posix() == \
        "eval/baseline-navigator"
    assert out(cli_main.parse_args(["--follow", "--run-dir", str(run)])) == run / "eval"


def test_merge_orders_replaces_and_keeps_one_protocol():
    a, b = an_evaluation("/r/b.pt", 200, 0.5), an_evaluation("/r/a.pt", 100, 0.9)
    merged = report.merge([a], b)
    assert [e.flights_trained for e in merged] == [100, 200]
    again = report.merge(merged, an_evaluation("/r/b.pt", 200, 0.1))
    assert [e.collision_rate for e in again] == [0.9, 0.1]
    other = report.merge(again, an_evaluation("/r/c.pt", 300, 0.0, flights=1000))
    assert [e.checkpoint for e in other] == ["/r/c.pt"]


def test_report_files(tmp_path):
    evaluations = [an_evaluation(f"/r/checkpoints/flights-{n:06d}.pt", n, c)
                   for n, c in ((100, 0.9), (200, 0.4), (300, 0.14))]
    path = report.write_report(tmp_path, evaluations)
    data = json.loads(path.read_text())
    assert REPORT_KEYS <= set(data) and data["flights_trained"] == 300
    assert [e["flights_trained"] for e in data["evaluations"]] == [100, 200, 300]
    md = (tmp_path / "report.md").read_text()
    assert "| flights-000300.pt | 300 | 14.0 |" in md and report.FIG3 in md
    for fig in (report.FIG3, report.FIG4):
        assert (tmp_path / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report.is_evaluated(tmp_path, "/r/checkpoints/flights-000200.pt")
    assert report.is_evaluated(tmp_path, "/r/checkpoints/flights-000200.pt", weights_version=1)
    assert not report.is_evaluated(tmp_path, "/r/checkpoints/flights-000200.pt", 2)
    table = report.format_table(report.load_evaluations(tmp_path)).splitlines()
    assert "collision %" in table[0] and "flights-000100.pt" in table[2] and len(table) == 5


def test_an_evaluation_reads_back_from_its_json_and_refuses_a_broken_one():
    e = an_evaluation("/r/checkpoints/flights-000100.pt", 100, 0.25, scene="s.json")
    assert Evaluation.from_dict(json.loads(json.dumps(e.to_dict()))) == e
    assert e.label == "flights-000100.pt" and not e.is_baseline
    older = {k: v for k, v in e.to_dict().items() if k not in ("workers", "flights_per_s")}
    assert Evaluation.from_dict({**older, "from_a_later_version": 1}).workers == 1
    for broken in ({k: v for k, v in e.to_dict().items() if k != "collision_rate"},
                   {**e.to_dict(), "collision_rate": "high"}, {**e.to_dict(), "checkpoint": 3}):
        with pytest.raises(ValueError):
            Evaluation.from_dict(broken)
