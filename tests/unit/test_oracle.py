"""The planner that asks which flights the 13 actions can fly at all (common/sim/planner.py,
and evaluator/oracle.py's command line)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.sim import planner
from common.sim.scene import Obstacle, Scene, Start
from common.sim.solids import Solids
from common.spec import FORWARD
from evaluator import oracle

START = (0.0, 0.0, 2.0)


def street(*obstacles: Obstacle) -> Scene:
    return Scene(goal=(20.0, 0.0, 2.0), start=Start(y_std=0.0), obstacles=obstacles,
                 street_width=16.0)


def test_an_empty_street_is_flown_straight_to_the_goal() -> None:
    verdict = planner.plan(street(), START)
    assert verdict.outcome == "flyable"
    assert verdict.steps == 18  # 1 m a step, the goal reached within 2 m of its 20 m


def test_a_wide_column_just_ahead_cannot_be_turned_around_within_15_degrees() -> None:
    # 1 m radius, 3 m ahead: passing it needs 1.25 m to the side by then, and 15° off the
    # goal's bearing gives 3 m * tan 15° = 0.8 m; the column reaches the ceiling
    near = street(Obstacle("column", (3.0, 0.0), radius=1.0))
    assert planner.plan(near, START).outcome == "unflyable"
    # 30° off it gives 3 m * tan 30° = 1.7 m: the wider turns of a run's turn_deg = 30 pass it
    assert planner.plan(near, START, turn_deg=30.0).outcome == "flyable"
    far = street(Obstacle("column", (10.0, 0.0), radius=1.0))
    verdict = planner.plan(far, START)
    assert verdict.outcome == "flyable" and verdict.steps > 18


def test_a_low_wall_is_flown_over_and_a_wall_to_the_ceiling_is_not() -> None:
    def wall(height: float) -> Obstacle:
        return Obstacle("wall", (8.0, 0.0), length=16.0, height=height, thickness=0.3)

    assert planner.plan(street(wall(1.5)), START).outcome == "flyable"
    assert planner.plan(street(wall(8.0)), START).outcome == "unflyable"


def test_with_its_velocity_the_drone_climbs_as_late_as_the_real_one() -> None:
    """The lagged model (the controller's time constant) needs more room to climb over a
    wall than the ideal drone, and more still when the drone is diving."""
    def wall_at(x: float) -> Scene:
        return street(Obstacle("wall", (x, 0.0), length=16.0, height=3.0, thickness=0.3))

    level, diving = (2.0, 0.0, 0.0), (2.0, 0.0, -1.0)
    assert planner.plan(wall_at(3.0), START).outcome == "flyable"
    assert planner.plan(wall_at(3.0), START, velocity=level).outcome == "unflyable"
    assert planner.plan(wall_at(3.5), START, velocity=level).outcome == "flyable"
    assert planner.plan(wall_at(3.5), START, velocity=diving).outcome == "unflyable"
    assert planner.plan(wall_at(4.0), START, velocity=diving).outcome == "flyable"
    # flying on at the commanded velocity, the model is the ideal drone
    assert planner.plan(street(), START, velocity=level).steps == 18


def test_the_drone_touches_what_is_within_its_radius_and_below_a_box_top() -> None:
    solids = Solids(street(Obstacle("cube", (5.0, 0.0), size=2.0)))
    points = np.array([[5.0, 1.2, 1.0],     # 0.2 m from the cube's side: touching
                       [5.0, 1.3, 1.0],     # 0.3 m from it: clear
                       [5.0, 0.0, 2.05],    # above its top, but the body's lower half in it
                       [5.0, 0.0, 2.2],     # clear above it
                       [0.0, 0.0, 0.05]])   # the ground
    assert solids.hit(points).tolist() == [True, False, True, False, True]


def test_a_budget_too_small_leaves_the_flight_undecided() -> None:
    verdict = planner.plan(street(Obstacle("column", (10.0, 0.0), radius=1.0)), START,
                          expansions=3)
    assert verdict.outcome == "undecided" and verdict.expanded == 3


def test_the_test_splits_flights_are_planned_with_the_evaluators_layouts() -> None:
    verdicts = oracle.plan_flights("test-hard", 3, progress=False)
    assert [v.index for v in verdicts] == [0, 1, 2]
    assert all(v.outcome == "flyable" for v in verdicts)
    s = oracle.summary(verdicts)
    assert s["flyable"] == 100.0 and s["flights"] == 3


def test_the_planner_flies_the_real_drone_around_a_column_to_the_goal() -> None:
    from common.sim.env import QuadNavEnv

    env = QuadNavEnv(scene=street(Obstacle("column", (10.0, 0.0), radius=1.0)), camera="fast")
    try:
        # searching one state deep, it takes the step nearest the goal: into the column
        greedy = oracle.fly_planned(env, 0, margin=0.0, expansions=1)
        result = oracle.fly_planned(env, 0)
    finally:
        env.close()
    assert greedy.outcome == "collision" and greedy.hit == "column"
    assert result.outcome == "goal" and result.steps > 18


def test_the_command_line_writes_each_flights_outcome(tmp_path, capsys) -> None:
    out = tmp_path / "fly.json"
    assert oracle.main(["--fly", "--split", "test", "--flights", "2", "--no-progress",
                        "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["mode"] == "fly" and len(record["flights"]) == 2
    assert record["turn_deg"] == 15.0
    assert "the planner flying the drone" in capsys.readouterr().out
    assert oracle.main(["--split", "test", "--flights", "1", "--no-progress", "--turn-deg", "30",
                        "--out", str(out)]) == 0
    assert json.loads(out.read_text())["turn_deg"] == 30.0
    assert "(turns 30° and 10°)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        oracle.main(["--turn-deg", "60"])
    assert "turn_deg must be a number in (0, 45]" in capsys.readouterr().err


def test_the_pilot_falls_back_to_its_inscribed_radius_where_the_careful_plan_has_no_path() -> None:
    from common.sim.env import QuadNavEnv

    # two walls to the ceiling 6 m ahead, 0.6 m apart 1.2 m to the left (reached only by
    # turning left at once): the inscribed 0.25 m radius passes, the careful plan's 0.36 m not
    def wall(y: float, length: float) -> Obstacle:
        return Obstacle("wall", (6.0, y), length=length, height=8.0, thickness=0.3)

    gap = street(wall(-3.55, 8.9), wall(4.75, 6.5))
    assert planner.plan(gap, START, radius=planner.FLY_RADIUS).outcome == "unflyable"
    loose = planner.plan(gap, START)
    assert loose.outcome == "flyable"
    env = QuadNavEnv(scene=gap, camera="fast")
    try:
        obs, info = env.reset(seed=0)
        where = tuple(env.state.position)
        pilot = planner.PlannerPilot(env)
        action = pilot.act(obs, 0.0, info["flight_state"], True)
    finally:
        env.close()
    assert action != FORWARD  # what the careful plan alone would take
    assert action == planner.plan(gap, where).first_action
