"""`evaluator --trace`: every step of the report's own flights, and the collision summary read
from it."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from common.sim.scene import Scene
from common.spec import NUM_ACTIONS, PolicyEnv
from evaluator import main as cli_main
from evaluator import trace
from evaluator.policy import baseline
from evaluator.protocol import FlightSettings, run_flights

SETTINGS = FlightSettings(env=PolicyEnv("fast", 40), seed=3)


@pytest.fixture(scope="module")
def traced():
    """The untrained network's 8 flights (some collide, some reach the goal), traced."""
    policy = baseline("untrained", seed=0)
    plain = run_flights(policy, SETTINGS, 8, progress=False)
    with_trace = run_flights(policy, replace(SETTINGS, trace=True), 8,
                             progress=False)
    return plain, with_trace


def test_tracing_changes_nothing_that_is_flown(traced):
    plain, with_trace = traced
    assert plain == with_trace  # outcomes, steps, rewards, hits, end heights: all equal
    assert all(r.trace is None for r in plain)
    assert {r.outcome for r in plain} >= {"collision", "goal"}, "a test that sees one outcome"


def test_a_trace_holds_every_step_and_the_q_values_each_action_came_from(traced):
    for r in traced[1]:
        t = r.trace
        assert len(t["position"]) == r.steps + 1
        for key in ("yaw_deg", "navigator_turn_deg", "action", "reward", "clearance_m"):
            assert len(t[key]) == r.steps, key
        q = np.asarray(t["q_values"])
        assert q.shape == (r.steps, NUM_ACTIONS)
        assert (q.argmax(axis=1) == np.asarray(t["action"])).all()  # greedy: ε = 0
        assert sum(t["reward"]) == pytest.approx(r.total_reward, abs=1e-3 * r.steps)
        assert Scene.from_dict(t["scene"]).goal[0] > t["position"][0][0]
        assert t["turn_deg"] == 15.0  # the actions' turns, as the checkpoint flies them
    # the last position is where the flight ended: these collisions are with the ground
    collided = [r for r in traced[1] if r.outcome == "collision"]
    assert collided and {r.hit for r in collided} == {"ground"}
    assert all(r.trace["position"][-1][2] < 0.2 < r.trace["position"][-2][2] for r in collided)


def test_the_navigator_trace_has_no_q_values(tmp_path):
    [r] = run_flights(baseline("navigator"), replace(SETTINGS, trace=True), 1,
                      progress=False)
    assert "q_values" not in r.trace and len(r.trace["action"]) == r.steps


def test_write_and_load_keep_the_flights_and_the_summary_reads_them(traced, tmp_path):
    path = trace.write(tmp_path / "t.jsonl", traced[1])
    flights = trace.load(path)
    assert [f["index"] for f in flights] == list(range(8))
    assert [f["outcome"] for f in flights] == [r.outcome for r in traced[1]]
    hits = trace.collisions(flights)
    assert [c.index for c in hits] == [r.index for r in traced[1] if r.outcome == "collision"]
    text = trace.summary(flights)
    assert f"collision {len(hits)}" in text and "weaving over the last 4 decisions" in text
    png = trace.plot(flights, tmp_path / "hits.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="without a trace"):
        trace.write(tmp_path / "u.jsonl", traced[0])


def test_evaluator_trace_writes_one_file_per_checkpoint_and_the_summary_command_reads_it(
        tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--baseline", "untrained", "--flights", "3", "--workers", "1",
                       "--camera", "fast", "--max-steps", "30", "--out", str(tmp_path),
                       "--trace", "--no-progress"])
    assert exit_info.value.code == 0
    path = tmp_path / "traces" / "baseline-untrained.jsonl"
    report = json.loads((tmp_path / "report.json").read_text())
    flights = trace.load(path)
    assert len(flights) == 3
    assert sum(f["outcome"] == "collision" for f in flights) / 3 == pytest.approx(
        report["collision_rate"])
    capsys.readouterr()
    assert trace.main([str(path)]) == 0
    assert capsys.readouterr().out.startswith("3 flights: ")
    (tmp_path / "bad.jsonl").write_text('{"index": 0}\n')
    assert trace.main([str(tmp_path / "bad.jsonl")]) == 2
    assert "bad.jsonl:1: not a flight's trace" in capsys.readouterr().err


def test_a_traced_flight_flies_again_from_its_scene_file(traced, tmp_path):
    policy = baseline("untrained", seed=0)
    for r in [next(r for r in traced[1] if r.outcome == o) for o in ("collision", "goal")]:
        path = tmp_path / f"flight-{r.index}.json"
        assert trace.main([str(trace.write(tmp_path / "t.jsonl", traced[1])), "--scene-of",
                           str(r.index), str(path)]) == 0
        settings = replace(SETTINGS, scene=str(path), trace=True)
        [again] = run_flights(policy, settings, 1, progress=False)
        assert (again.outcome, again.hit, again.steps) == (r.outcome, r.hit, r.steps)
        assert again.trace["action"] == r.trace["action"]
        assert again.trace["position"] == r.trace["position"]
    assert trace.main([str(tmp_path / "t.jsonl"), "--scene-of", "99", str(path)]) == 2
