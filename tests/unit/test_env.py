"""The PyBullet street environment (docs/design.md §1), each behaviour shown by a real flight."""

from __future__ import annotations

import dataclasses
import json
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import common.sim
from common.config import load_config
from common.sim.camera import FAR, to_metres
from common.sim.env import CAMERA_OFFSET, COLLISION_PENALTY, QuadNavEnv
from common.sim.navigator import navigator_climb_m_s
from common.sim.scene import Obstacle, Scene, Start
from common.spec import (
    ACTIONS,
    FORWARD,
    NUM_ACTIONS,
    Action,
    Altitude,
    PolicyEnv,
    action_table,
    check_turn,
    command,
    policy_card,
)


def open_street(goal=(30.0, 0.0, 2.0), obstacles=()) -> Scene:
    """A street with no houses in the way: start at (0, 0, 2) facing +x."""
    return Scene(goal=goal, start=Start(y_std=0.0), obstacles=tuple(obstacles))


def fly(env: QuadNavEnv, action: int = FORWARD, limit: int = 200):
    rewards, infos = [], []
    for _ in range(limit):
        _, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            return rewards, infos, terminated, truncated
    raise AssertionError("flight did not end")


@pytest.fixture
def make_env():
    envs = []

    def make(**kwargs) -> QuadNavEnv:
        envs.append(QuadNavEnv(**kwargs))
        return envs[-1]

    yield make
    for env in envs:
        env.close()


@pytest.mark.parametrize("split", ["train", "test", "test-hard"])
def test_check_env_passes(split):
    env = gym.make("QuadNav-v0", split=split, scene=None)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_spaces_and_registration():
    for env_id in (common.sim.ENV_ID, "common.sim:QuadNav-v0"):
        env = gym.make(env_id)
        try:
            assert env.observation_space == gym.spaces.Box(0, 255, (4, 80, 80), np.uint8)
            assert env.action_space == gym.spaces.Discrete(13)
            obs, info = env.reset(seed=0)
            assert obs.shape == (4, 80, 80) and obs.dtype == np.uint8
            # the paper's queue starts as the first frame repeated
            assert all(np.array_equal(obs[0], obs[i]) for i in range(4))
            assert {"position", "distance", "collided", "reached_goal",
                    "navigator_turn_deg"} <= info.keys()
        finally:
            env.close()


def test_the_navigator_glides_to_the_goal_and_joins_the_actions_climb_up_to_its_cap():
    goal = (30.0, 0.0, 2.0)
    # 3 m to go down over 30 m at 2 m/s: 15 s, 0.2 m/s; it does not depend on the heading
    assert navigator_climb_m_s((0.0, 0.0, 5.0), goal, 0.5) == pytest.approx(-0.2)
    assert navigator_climb_m_s((30.0, 30.0, -1.0), goal, 0.5) == pytest.approx(0.2)
    # close to the goal, or over it, the cap; within a step, at least one decision period
    assert navigator_climb_m_s((28.0, 0.0, 5.0), goal, 0.5) == -0.5
    assert navigator_climb_m_s((30.0, 0.0, 2.1), goal, 0.5) == pytest.approx(-0.2)
    assert navigator_climb_m_s((30.0, 0.0, 6.0), goal, 0.0) == 0.0  # the paper: none
    up = next(i for i, a in enumerate(ACTIONS) if a.altitude is Altitude.UP)
    assert command(up, 10.0, -0.5).climb_m_s == 0.5 and command(up, 10.0).climb_m_s == 1.0
    assert command(FORWARD, 0.0, 0.3).climb_m_s == 0.3


def test_the_policy_cards_glide_is_the_navigators():
    """docs/policy.md's client formula, from the card's fields alone, is the env's glide."""
    card = policy_card(PolicyEnv("fast", 150, navigator_climb=0.5))
    assert "navigator_climb_m_s" in card["navigator"]
    cap, goal = card["navigator_climb_m_s"], (30.0, 4.0, 2.0)
    for x, y, z in [(0.0, 0.0, 6.0), (25.0, 3.0, 1.0), (30.0, 4.0, 3.5), (29.9, 4.0, 2.05)]:
        d = math.hypot(goal[0] - x, goal[1] - y)
        glide = (goal[2] - z) / max(d / card["forward_m_s"], card["decision_period_s"])
        assert max(-cap, min(cap, glide)) == pytest.approx(
            navigator_climb_m_s((x, y, z), goal, 0.5))


def test_a_policy_env_is_read_from_a_training_config_and_checked():
    cfg = dataclasses.replace(load_config("taught"), turn_deg=30.0, navigator_climb=0.5)
    assert PolicyEnv.of(dataclasses.asdict(cfg)) == cfg.policy_env == PolicyEnv("wide", 150,
                                                                                  0.5, 30.0)
    assert PolicyEnv.of({}) == PolicyEnv.of(None) == PolicyEnv()  # a config from before them
    assert PolicyEnv(turn_deg=30).turn_deg == 30.0 and isinstance(PolicyEnv(turn_deg=30).turn_deg,
                                                                  float)
    env = QuadNavEnv(camera="fast", max_steps=40, turn_deg=30.0)
    try:
        assert env.policy_env == PolicyEnv("fast", 40, turn_deg=30.0)
    finally:
        env.close()
    for bad, field in (({"camera": "fisheye"}, "camera"), ({"max_steps": 0}, "max_steps"),
                       ({"max_steps": True}, "max_steps"), ({"turn_deg": 90}, "turn_deg"),
                       ({"navigator_climb": -1}, "navigator_climb")):
        with pytest.raises(ValueError, match=field):
            PolicyEnv.of(bad)


def test_action_table():
    assert NUM_ACTIONS == len(ACTIONS) == 13
    assert ACTIONS[FORWARD].turn_deg == 0 and ACTIONS[FORWARD].altitude is Altitude.LEVEL
    grid = {(a.altitude, a.turn_deg) for a in ACTIONS[:12]}
    assert grid == {(alt, t) for alt in Altitude for t in (15.0, 5.0, -5.0, -15.0)}
    assert action_table() == ACTIONS
    wide = action_table(30.0)  # the same indices, each turn twice as wide
    assert [a.altitude for a in wide] == [a.altitude for a in ACTIONS]
    assert [a.turn_deg for a in wide] == [2 * a.turn_deg for a in ACTIONS]
    assert [a.name for a in wide[4:8]] == ["level-left30", "level-left10", "level-right10",
                                           "level-right30"]
    assert command(4, 2.0, turn_deg=30.0).turn_deg == 32.0 and command(4, 2.0).turn_deg == 17.0
    for bad in (0, -15.0, 46.0, "30", True, None):
        with pytest.raises(ValueError, match="turn_deg"):
            check_turn(bad)


def test_a_wider_turn_turns_the_drone_further_off_the_goals_bearing(make_env):
    """Holding the wide left turn, the drone's heading settles the turn off the goal's bearing:
    15° by default, 30° with `turn_deg=30`, and it drifts that much further to the left."""
    def hold_left(turn_deg: float) -> tuple[float, float]:
        env = make_env(scene=open_street(goal=(200.0, 0.0, 2.0)), max_steps=8,
                       turn_deg=turn_deg)
        env.reset(seed=0)
        _, infos, _, _ = fly(env, ACTIONS.index(Action(Altitude.LEVEL, 15.0)))
        x, y, _ = infos[-1]["position"]
        bearing = math.degrees(math.atan2(-y, 200.0 - x))
        return infos[-1]["yaw_deg"] - bearing, y

    (off15, y15), (off30, y30) = hold_left(15.0), hold_left(30.0)
    assert off15 == pytest.approx(15.0, abs=3.0) and off30 == pytest.approx(30.0, abs=5.0)
    assert y30 > 1.7 * y15 > 0
    with pytest.raises(ValueError, match="turn_deg"):
        QuadNavEnv(turn_deg=60.0)


@pytest.mark.parametrize("obstacle", [
    Obstacle("wall", (12.0, 0.0), length=16.0, height=4.0, thickness=0.4),
    Obstacle("column", (12.0, 0.0), radius=0.4),
    Obstacle("cube", (12.0, 0.2), size=2.8),
], ids=["wall", "column", "cube"])
def test_flying_into_an_obstacle_collides_and_terminates(make_env, obstacle):
    env = make_env(scene=open_street(obstacles=[obstacle]))
    _, info0 = env.reset(seed=0)
    rewards, infos, terminated, truncated = fly(env)
    assert terminated and not truncated
    assert infos[-1]["collided"] and not infos[-1]["reached_goal"]
    assert infos[-1]["hit"] == obstacle.kind and all(i["hit"] is None for i in infos[:-1])
    # stopped at the obstacle, not beyond it
    assert infos[-1]["position"][0] < obstacle.center[0]
    # last reward = progress during that step - 50
    progress = infos[-2]["distance"] - infos[-1]["distance"]
    assert rewards[-1] == pytest.approx(progress - COLLISION_PENALTY, abs=1e-6)
    assert -0.5 < progress < 1.5
    assert sum(rewards) == pytest.approx(info0["distance"] - infos[-1]["distance"]
                                         - COLLISION_PENALTY, abs=1e-6)


def test_the_collision_penalty_is_what_the_last_step_loses(make_env):
    """The same flight into a column with the penalty doubled: every reward as the paper's but
    the collision's, which loses 50 more."""
    column = [Obstacle("column", (12.0, 0.0), radius=0.4)]
    paper, harsh = (make_env(scene=open_street(obstacles=column), **kw)
                    for kw in ({}, {"collision_penalty": 100.0}))
    paper.reset(seed=0)
    harsh.reset(seed=0)
    paper_rewards, infos, terminated, _ = fly(paper)
    harsh_rewards, harsh_infos, _, _ = fly(harsh)
    assert terminated and harsh_infos[-1]["hit"] == infos[-1]["hit"] == "column"
    np.testing.assert_allclose(harsh_rewards[:-1], paper_rewards[:-1], atol=1e-9)
    assert harsh_rewards[-1] == pytest.approx(paper_rewards[-1] - 50.0, abs=1e-6)
    for bad in (0.0, -1.0, math.inf, True):
        with pytest.raises(ValueError, match="collision_penalty"):
            QuadNavEnv(collision_penalty=bad)


@pytest.mark.parametrize(("altitude", "hit"), [(Altitude.DOWN, "ground"),
                                               (Altitude.UP, "ceiling")])
def test_a_collision_says_what_it_hit(make_env, altitude, hit):
    env = make_env(scene=open_street(goal=(200.0, 0.0, 2.0)))
    env.reset(seed=0)
    action = ACTIONS.index(next(a for a in ACTIONS if a.altitude is altitude))
    _, infos, terminated, _ = fly(env, action)
    assert terminated and infos[-1]["collided"] and infos[-1]["hit"] == hit


def test_the_navigator_climb_takes_the_drone_to_a_goal_above_it(make_env):
    """The goal is 3 m above the start: the paper's navigator passes it by 3 m (the altitude is
    the DQN's alone), the navigator's glide reaches it with the forward action alone."""
    goal = (30.0, 0.0, 5.0)
    paper = make_env(scene=open_street(goal=goal), max_steps=30)
    paper.reset(seed=0)
    _, infos, terminated, truncated = fly(paper)
    assert truncated and not infos[-1]["reached_goal"]
    assert abs(infos[-1]["position"][2] - 2.0) < 0.3  # level flight
    climbing = make_env(scene=open_street(goal=goal), max_steps=30, navigator_climb=0.5)
    climbing.reset(seed=0)
    _, infos, terminated, _ = fly(climbing)
    assert terminated and infos[-1]["reached_goal"] and not infos[-1]["collided"]
    zs = [i["position"][2] for i in infos]
    assert all(b >= a - 0.05 for a, b in zip(zs, zs[1:], strict=False))  # it only climbs
    # a glide: 3 m over 30 m at 2 m/s is 0.2 m/s, 0.1 m a step, steeper as the goal nears
    rises = [b - a for a, b in zip(zs[2:8], zs[3:9], strict=True)]
    assert all(r == pytest.approx(0.1, abs=0.04) for r in rises)
    with pytest.raises(ValueError, match="navigator_climb"):
        QuadNavEnv(navigator_climb=1.5)


def test_the_clearance_penalty_charges_each_step_that_ends_near_a_solid(make_env):
    """A column 1 m beside the line: the drone passes it at 0.7 m. With the shaping on, each
    step loses the penalty times how far inside the margin it ended, the same flight otherwise;
    off (the default, and the evaluator's), the reward is the paper's."""
    column = Obstacle("column", (10.0, 1.0), radius=0.3)
    plain = make_env(scene=open_street(obstacles=[column]))
    shaped = make_env(scene=open_street(obstacles=[column]), clearance_penalty=2.0,
                      clearance_margin=1.0)
    plain.reset(seed=0)
    shaped.reset(seed=0)
    paper_rewards, infos, terminated, _ = fly(plain)
    shaped_rewards, shaped_infos, _, _ = fly(shaped)
    assert terminated and infos[-1]["reached_goal"]
    assert len(shaped_infos) == len(infos)
    charged = 0
    for paper_r, shaped_r, info, other in zip(paper_rewards, shaped_rewards, infos,
                                              shaped_infos, strict=True):
        np.testing.assert_allclose(other["position"], info["position"])  # the same flight
        x, y, _ = info["position"]
        clearance = math.hypot(x - 10.0, y - 1.0) - 0.3
        assert paper_r - shaped_r == pytest.approx(2.0 * max(1.0 - clearance, 0.0), abs=1e-6)
        charged += clearance < 1.0
    assert 1 <= charged <= 3  # 1 m a step: the steps that end within 1 m of the column
    assert shaped.clearance() == pytest.approx(math.hypot(*np.subtract(
        shaped_infos[-1]["position"][:2], (10.0, 1.0))) - 0.3)
    for bad in ({"clearance_penalty": -1.0}, {"clearance_margin": 0.0},
                {"clearance_penalty": math.nan}, {"clearance_margin": True}):
        with pytest.raises(ValueError, match="clearance_"):
            QuadNavEnv(**bad)


def test_navigator_alone_reaches_an_unobstructed_goal(make_env):
    env = make_env(scene=open_street(goal=(30.0, 8.0, 2.0)))
    env.reset(seed=0)
    rewards, infos, terminated, truncated = fly(env)
    assert terminated and not truncated
    assert infos[-1]["reached_goal"] and not infos[-1]["collided"]
    assert infos[-1]["distance"] <= 2.0
    # approaching the goal earns a positive reward every step
    assert all(r > 0 for r in rewards)
    assert sum(rewards) == pytest.approx(np.hypot(30.0, 8.0) - infos[-1]["distance"], abs=0.1)


def test_metric_depth_of_a_wall_at_known_distance(make_env):
    wall_x, thickness = 10.0, 0.4
    wall = Obstacle("wall", (wall_x, 0.0), length=30.0, height=7.5, thickness=thickness)
    env = make_env(scene=open_street(obstacles=[wall]))
    obs, info = env.reset(seed=0)
    expected = wall_x - thickness / 2 - (info["position"][0] + CAMERA_OFFSET)
    centre = to_metres(obs[-1][30:50, 30:50])
    assert np.all(np.abs(centre - expected) <= 0.05 * expected)
    # the full-resolution metric depth too, before quantisation
    depth = env.camera.render_metric((CAMERA_OFFSET, 0.0, 2.0), (1, 0, 0), (0, 0, 1))
    assert abs(depth[72, 128] - expected) <= 0.05 * expected
    # nothing within the far plane reads as FAR (255) in the frame
    empty = make_env(scene=open_street())
    obs, _ = empty.reset(seed=0)
    assert obs[-1][40, 40] == 255
    assert to_metres(obs[-1]).max() == pytest.approx(FAR)


def test_the_wide_camera_sees_a_column_the_90_degree_one_does_not(make_env):
    """A column 50° to the left of the heading, 4 m away: outside the 90° view (45° each
    side), inside the wide camera's 120° (60°). Its nearest depth along the camera's axis is
    the centre's, 4 cos 50° m, less the camera's offset and the radius."""
    column = Obstacle("column", (4 * math.cos(math.radians(50)), 4 * math.sin(math.radians(50))),
                      radius=0.3)
    horizon = {}
    for mode in ("fast", "wide"):
        obs, _ = make_env(scene=open_street(obstacles=[column]), camera=mode).reset(seed=0)
        horizon[mode] = to_metres(obs[-1][36:44])  # the rows about the horizon
    assert horizon["fast"].min() == pytest.approx(FAR)  # nothing but open street in view
    nearest = horizon["wide"].min()
    assert nearest == pytest.approx(4 * math.cos(math.radians(50)) - CAMERA_OFFSET - 0.3,
                                    abs=0.1)
    # the column is in the left columns of the frame, and the wide card says 120°
    assert np.unravel_index(horizon["wide"].argmin(), horizon["wide"].shape)[1] < 20
    assert policy_card(PolicyEnv("wide", 150))["camera"]["hfov_deg"] == 120.0
    assert policy_card(PolicyEnv("fast", 150))["camera"]["hfov_deg"] == 90.0



def test_a_street_mirrored_left_to_right_is_seen_in_frames_flipped_left_to_right(make_env):
    """What the learner's mirror augmentation (`learner.augment.random_mirror`) relies on: the
    frames of a layout and of its mirror image (y -> -y) are each other's mirror
    (`mirror_columns`: flipped, one column over), step for step, when the drone turns the other
    way in the mirror (`common.spec.MIRRORED`): exactly at the start, and to within the
    physics' own asymmetry (under 0.3 % of the pixels) after four steps."""
    from common.spec import MIRRORED
    from learner.augment import mirror_columns

    layout = [Obstacle("column", (6.0, 1.2), radius=0.4), Obstacle("cube", (9.0, -2.5), size=1.5),
              Obstacle("wall", (14.0, 2.0), length=5.0, height=3.0, thickness=0.3, yaw_deg=30.0)]
    mirror = [Obstacle(o.kind, (o.center[0], -o.center[1]), size=o.size, radius=o.radius,
                       length=o.length, height=o.height, thickness=o.thickness,
                       yaw_deg=-o.yaw_deg) for o in layout]
    for camera in ("wide", "fast"):
        envs = [make_env(scene=open_street(goal=(30.0, y, 2.0), obstacles=obs), camera=camera)
                for y, obs in ((3.0, layout), (-3.0, mirror))]
        frames = [env.reset(seed=0)[0] for env in envs]
        columns = mirror_columns(frames[0].shape[-1])
        assert np.array_equal(frames[0][..., 1:], frames[1][..., columns][..., 1:])
        assert not np.array_equal(frames[0], frames[1])  # the layout is not its own mirror
        assert not np.array_equal(frames[0], frames[1][..., ::-1])  # nor a plain flip's
        for action in (4, 4, 1, 12):  # left 15° twice, up-left 5°, forward: right in the mirror
            frames = [envs[0].step(action)[0], envs[1].step(MIRRORED[action])[0]]
        assert (frames[0][..., 1:] != frames[1][..., columns][..., 1:]).mean() < 0.003


def test_the_min_reduced_wide_camera_does_not_miss_a_thin_column(make_env):
    """A column of 0.1 m radius 10 m ahead, moved across one frame pixel (1.5°, 0.26 m there)
    in 12 steps: the wide camera samples each pixel's centre and misses it in some of these
    frames; "wide-min" renders 3x finer across and keeps the nearest depth of each 3 pixels,
    so it sees the column in every one, at its depth (the centre's distance less the camera's
    offset and the radius)."""
    offsets = np.linspace(0.0, 0.26, 12)
    nearest = {}
    for mode in ("wide", "wide-min"):
        env = make_env(scene=open_street(), camera=mode)
        nearest[mode] = []
        for y in offsets:
            env.fixed_scene = open_street(obstacles=[Obstacle("column", (10.0, float(y)),
                                                              radius=0.1)])
            obs, _ = env.reset(seed=0)
            nearest[mode].append(to_metres(obs[-1][36:44]).min())
    assert max(nearest["wide"]) == pytest.approx(FAR)  # missed between pixel centres
    assert nearest["wide-min"] == pytest.approx(
        [math.hypot(10.0, y) - CAMERA_OFFSET - 0.1 for y in offsets], abs=0.1)
    card = policy_card(PolicyEnv("wide-min", 150))["camera"]
    assert card["image_px"] == [240, 80] and "nearest" in card["to_80x80"]


def test_the_flight_state_is_the_goals_height_and_distance_and_the_range_below(make_env):
    """Over open ground the range below is the height; over a 1 m cube it is 1 m less."""
    cube = Obstacle("cube", (6.0, 0.0), size=1.0)
    env = make_env(scene=open_street(goal=(30.0, 0.0, 3.0), obstacles=[cube]), camera="fast")
    _, info = env.reset(seed=0)
    x, y, z = info["position"]
    np.testing.assert_allclose(info["flight_state"], [3.0 - z, 30.0 - x, z], atol=1e-4)
    below = []
    for _ in range(8):  # level and forward: over the cube and past it, high enough at 2 m
        _, _, terminated, _, info = env.step(FORWARD)
        assert not terminated
        x, _, z = info["position"]
        below.append((x, info["flight_state"][2] - z))
    over = [d for x, d in below if 5.6 < x < 6.4]  # the centre over the cube's top
    assert over and all(d == pytest.approx(-1.0, abs=0.01) for d in over)
    assert any(x > 7.0 and d == pytest.approx(0.0, abs=0.01) for x, d in below)


def test_same_seed_same_observations(make_env):
    a, b = make_env(split="train"), make_env(split="train")
    actions = np.random.default_rng(0).integers(0, NUM_ACTIONS, 30)
    for env_seed in (3, 4):
        obs_a, _ = a.reset(seed=env_seed)
        obs_b, _ = b.reset(seed=env_seed)
        assert np.array_equal(obs_a, obs_b)
        for action in actions:
            ra, rb = a.step(int(action)), b.step(int(action))
            assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]
            if ra[2] or ra[3]:
                break
    other, _ = a.reset(seed=5)
    assert not np.array_equal(other, b.reset(seed=4)[0])


def test_scene_file_flies(make_env, tmp_path):
    scene = open_street(obstacles=[Obstacle("column", (12.0, 0.0), radius=0.4)])
    path = tmp_path / "street.json"
    path.write_text(json.dumps(scene.to_dict()))
    env = gym.make("QuadNav-v0", scene=str(path))
    try:
        env.reset(seed=0)
        *_, terminated, _ = fly(env.unwrapped)
        assert terminated
        assert env.unwrapped.scene == scene
    finally:
        env.close()


def test_hard_split_flies(make_env):
    env = make_env(split="train-hard", camera="fast")
    obs, info = env.reset(seed=0)
    assert info["scene"].startswith("train-hard-") and 4 <= len(env.scene.obstacles) <= 8
    assert obs.shape == (4, 80, 80)
    *_, terminated, truncated = fly(env, limit=150)
    assert terminated or truncated


def test_reset_option_changes_the_split(make_env):
    env = make_env(split="train", camera="fast")
    assert env.reset(seed=0)[1]["scene"].startswith("train-")
    assert env.reset(options={"split": "train-hard"})[1]["scene"].startswith("train-hard-")
    assert env.reset()[1]["scene"].startswith("train-hard-")  # until told otherwise
    with pytest.raises(ValueError, match="split must be one of"):
        env.reset(options={"split": "hard"})


def wall_street() -> Scene:
    wall = Obstacle("wall", (10.0, 0.0), length=30.0, height=7.5, thickness=0.4)
    return open_street(obstacles=[wall])


def frames(env: QuadNavEnv, seed: int, steps: int = 3) -> list[np.ndarray]:
    out = [env.reset(seed=seed)[0][-1]]
    out += [env.step(FORWARD)[0][-1] for _ in range(steps)]
    return out


def test_noise_and_dropout_off_give_the_clean_frames_and_places(make_env):
    plain = make_env(split="train", camera="fast")
    off = make_env(split="train", camera="fast", depth_noise=0.0, dropout=0.0)
    noisy = make_env(split="train", camera="fast", depth_noise=0.05, dropout=0.1)
    for seed in (3, 4):
        assert all(np.array_equal(a, b) for a, b in zip(frames(plain, seed), frames(off, seed),
                                                         strict=True))
        frames(noisy, seed)  # the sensor's draws leave the layouts, starts and flights alone
        assert noisy.scene == plain.scene and noisy.state.position == plain.state.position
    with pytest.raises(ValueError, match="dropout"):
        QuadNavEnv(dropout=1.0)
    with pytest.raises(ValueError, match="depth_noise"):
        QuadNavEnv(depth_noise=-0.1)


def test_noise_and_dropout_are_seeded(make_env):
    a = make_env(scene=wall_street(), camera="fast", depth_noise=0.05, dropout=0.1)
    b = make_env(scene=wall_street(), camera="fast", depth_noise=0.05, dropout=0.1)
    clean = make_env(scene=wall_street(), camera="fast")
    first = frames(a, 1)
    assert all(np.array_equal(x, y) for x, y in zip(first, frames(b, 1), strict=True))
    assert not any(np.array_equal(x, y) for x, y in zip(first, frames(clean, 1), strict=True))
    assert not np.array_equal(first[0], frames(a, 2, steps=0)[0])  # another seed, other noise
    # the same view again without a seed: the sensor's stream goes on
    again = a.reset()[0][-1], a.reset()[0][-1]
    assert not np.array_equal(*again)
    assert np.array_equal(clean.reset()[0][-1], clean.reset()[0][-1])


def test_dropout_pixels_read_far(make_env):
    clean = make_env(scene=wall_street(), camera="fast").reset(seed=0)[0][-1]
    dropped = make_env(scene=wall_street(), camera="fast", dropout=0.2).reset(seed=0)[0][-1]
    changed = dropped != clean
    assert np.all(dropped[changed] == 255)  # no return: the code for nothing within range
    near = clean < 255
    assert 0.15 < changed[near].mean() < 0.25


def test_depth_noise_is_relative_to_depth(make_env):
    clean = make_env(scene=wall_street(), camera="fast").reset(seed=0)[0][-1]
    noisy = make_env(scene=wall_street(), camera="fast", depth_noise=0.05).reset(seed=0)[0][-1]
    assert np.array_equal(noisy[clean == 255], clean[clean == 255])  # no return, no noise
    wall = to_metres(clean[30:50, 30:50]), to_metres(noisy[30:50, 30:50])
    relative = (wall[1] - wall[0]) / wall[0]
    assert abs(relative.mean()) < 0.01 and 0.04 < relative.std() < 0.06


@pytest.mark.slow
def test_navigator_alone_collides_in_most_test_flights(make_env):
    """The obstacles really are on the path (>= 80 % of 200 test-split flights).

    The navigator-only policy ignores the observation, so the fast camera gives the very same
    flights as the default one, in a fifth of the time.
    """
    env = make_env(split="test", camera="fast")
    env.reset(seed=2024)
    collided = 0
    for _ in range(200):
        env.reset()
        collided += fly(env)[1][-1]["collided"]
    assert collided >= 160
