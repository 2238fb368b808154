"""What `python -m evaluator.trace` reads from a collision's last steps, on hand-made flights."""

from __future__ import annotations

import pytest

from common.spec import ACTIONS
from evaluator import trace

LEFT5, RIGHT5, RIGHT15 = (ACTIONS.index(a) for a in ACTIONS
                          if a.altitude.name == "LEVEL" and a.turn_deg in (5, -5, -15))


def flight(actions, nav, positions, *, hit="column", outcome="collision"):
    return {"index": 7, "outcome": outcome, "hit": hit if outcome == "collision" else None,
            "steps": len(actions), "action": actions, "navigator_turn_deg": nav,
            "yaw_deg": [0.0] * len(actions), "position": positions,
            "scene": {"obstacles": [{"kind": "column", "center": [5.0, 0.0], "radius": 0.3},
                                    {"kind": "column", "center": [5.0, 9.0], "radius": 0.3},
                                    {"kind": "cube", "center": [4.0, 0.0], "size": 1.0}]}}


def test_turns_that_change_side_every_step_weave():
    assert trace.weaves([5, -5, 5, -5]) and trace.weaves([15, -5])
    assert not trace.weaves([5, 5, -5, 5])       # one step kept the side
    assert not trace.weaves([-15, -15, -15])     # committed
    assert not trace.weaves([5, 0, -5])          # a straight step between
    assert not trace.weaves([5])


def test_a_weaving_collision_flies_on_at_the_column_it_hits():
    positions = [[x, 0.0, 2.0] for x in (0.0, 1.0, 2.0, 3.0, 4.0, 4.6)]
    f = flight([LEFT5, LEFT5, RIGHT5, LEFT5, RIGHT5], [0.0, -5.0, 5.0, -5.0, 5.0], positions)
    [c] = trace.collisions([f, flight([LEFT5], [0.0], positions[:2], outcome="goal")])
    assert c.index == 7 and c.hit == "column" and c.weave
    assert c.actions == ("L+5", "L-5", "L+5", "L-5")
    assert c.net_turn_deg == 0.0
    # the nearest column to the end, not the one across the street; straight ahead of the heading
    assert c.sightings == ((0.0, 4.0), (0.0, 3.0), (0.0, 2.0), (0.0, 1.0))


def test_a_committed_turn_is_not_a_weave_and_bearings_are_from_the_heading():
    f = flight([RIGHT15, RIGHT15], [15.0, 15.0], [[0.0, 0.0, 2.0], [1.0, -1.0, 2.0],
                                                 [2.0, -1.0, 2.0]])
    f["yaw_deg"] = [0.0, -45.0]
    [c] = trace.collisions([f])
    assert not c.weave and c.net_turn_deg == 0.0
    [wide] = trace.collisions([{**f, "turn_deg": 30.0}])  # a run's wider turns: right 30° each
    assert wide.actions == ("L-30", "L-30") and wide.net_turn_deg == -30.0
    assert c.sightings[0] == (0.0, 5.0)  # (5, 0) seen from the start, dead ahead...
    # ...and from (1, -1) with the heading 45° right: 14° left of the street, 59° of the heading
    assert c.sightings[1] == (pytest.approx(59.0, abs=0.5), 4.1)


def test_a_hit_that_is_no_obstacle_has_no_sighting():
    [c] = trace.collisions([flight([LEFT5, LEFT5], [0.0, 0.0],
                                   [[0.0, 0.0, 2.0]] * 3, hit="house")])
    assert c.sightings == ()


def test_trace_file_names():
    assert trace.file_name("flights-000300.pt") == "flights-000300.jsonl"
    assert trace.file_name("flights-000300.pt#ensemble-4") == "flights-000300-ensemble-4.jsonl"
    assert trace.file_name("baseline:navigator") == "baseline-navigator.jsonl"
