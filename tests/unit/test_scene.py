"""Scenes: procedural layouts, the train/test split, the file schema."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from common.sim.layouts import MIN_GAP, generate, place_id
from common.sim.scene import SPLITS, Obstacle, Scene, load_scene

DOCS = Path(__file__).resolve().parents[2] / "docs" / "scene-format.md"


def test_no_test_layout_equals_a_train_layout():
    train = {generate("train", s).fingerprint() for s in range(1000)}
    test = {generate("test", s).fingerprint() for s in range(1000)}
    assert len(train) == 1000 and len(test) == 1000
    assert not train & test
    # by construction: train places are even, test places odd
    assert {place_id("train", s) % 2 for s in range(1000)} == {0}
    assert {place_id("test", s) % 2 for s in range(1000)} == {1}


def test_layouts_are_a_function_of_the_seed():
    assert generate("test", 7) == generate("test", 7)
    assert generate("test", 7) != generate("test", 8)


def test_every_layout_has_an_obstacle_on_the_start_goal_line():
    for seed in range(200):
        scene = generate("train", seed)
        assert 1 <= len(scene.obstacles) <= 3
        (sx, sy), (gx, gy) = (scene.start.x, scene.start.y_mean), scene.goal[:2]
        first = scene.obstacles[0]
        # distance of its centre from the line, relative to its size
        cross = abs((gx - sx) * (first.center[1] - sy) - (gy - sy) * (first.center[0] - sx))
        assert cross / ((gx - sx) ** 2 + (gy - sy) ** 2) ** 0.5 <= 0.31
        if first.kind == "cube":
            assert first.size >= 2.5  # reaches the 2 m flight altitude


# Computed with the generator as it was before the hard splits: the standard layouts must
# never change (a run's places would silently become others).
PINNED = [
    ("train", 0, "938746e6101a154bbe7dedef60c04acd115fe1301afb101d13ecac6cd9ba2345"),
    ("train", 1, "40cbcd89f98f35fe9ae60a168a046431a178e73d3853e87263a7c92e14d8acf9"),
    ("train", 7, "7a68dbf988312c565d200181d723c6432d409ee293ec22de5d30c65e4af9a156"),
    ("train", 123, "2b667f0502dc8d3c8e87e9e765ada8a1829cf7e6f35bffa5b6ad5af9fa63fd1f"),
    ("test", 0, "91ded76a0ea26c4e940effa2764a28162c7845a7726100e6d1753796f8d3bdc7"),
    ("test", 7, "0e368d43e8ad28dbec930dd628ee0b983e8fe76e617215c978e4007922a7bec4"),
    ("test", 999, "36e498d44d44bfe4728a371716ec2cc6d6a223abc72f058379d9a469fccf858a"),
]
ALL_200 = "c3e0ea6d3d1c90cf5b76c492414e421b9d46521e076d9e4a58770008bbb4c75a"
"""sha256 of the full-precision JSON of train and test seeds 0-199, in that order."""


@pytest.mark.parametrize("split, seed, fingerprint", PINNED)
def test_standard_layouts_are_pinned(split, seed, fingerprint):
    assert generate(split, seed).fingerprint() == fingerprint


def test_standard_layouts_are_pinned_to_the_bit():
    digest = hashlib.sha256()
    for split in ("train", "test"):
        for seed in range(200):
            digest.update(json.dumps(generate(split, seed).to_dict(), sort_keys=True).encode())
    assert digest.hexdigest() == ALL_200


# --- the hard splits ----------------------------------------------------------------------

HARD_SEEDS = range(150)


def hard_layouts(split):
    return [generate(split, s) for s in HARD_SEEDS]


@pytest.fixture(scope="module")
def hard():
    return {split: hard_layouts(split) for split in ("train-hard", "test-hard")}


def unnamed(scene: Scene) -> str:
    """The fingerprint of the layout alone (a scene's name says its split and seed)."""
    return dataclasses.replace(scene, name="").fingerprint()


def test_the_splits():
    assert SPLITS == ("train", "test", "train-hard", "test-hard")
    assert {place_id("train-hard", s) % 2 for s in range(100)} == {0}
    assert {place_id("test-hard", s) % 2 for s in range(100)} == {1}
    with pytest.raises(ValueError, match="train-hard, test-hard"):
        generate("hard", 0)


def test_hard_splits_are_disjoint_and_never_standard(hard):
    train = {unnamed(s) for s in hard["train-hard"]}
    test = {unnamed(s) for s in hard["test-hard"]}
    assert len(train) == len(test) == len(HARD_SEEDS)
    assert not train & test
    standard = {unnamed(generate(split, s)) for split in ("train", "test") for s in HARD_SEEDS}
    assert not (train | test) & standard
    # by construction: a standard layout has 1-3 obstacles, a hard one 4-8
    assert all(len(generate("train", s).obstacles) <= 3 for s in HARD_SEEDS)


def test_hard_layouts_are_a_function_of_the_seed():
    assert generate("test-hard", 7) == generate("test-hard", 7)
    assert generate("train-hard", 7) == generate("train-hard", 7)
    assert generate("test-hard", 7) != generate("test-hard", 8)


def test_hard_layouts_are_dense_long_and_narrow(hard):
    for scene in hard["train-hard"] + hard["test-hard"]:
        assert 4 <= len(scene.obstacles) <= 8
        assert 40.0 <= scene.goal[0] <= 60.0
        assert 14.0 <= scene.street_width <= 20.0  # standard: 20-26 m
    counts = {len(s.obstacles) for s in hard["train-hard"]}
    assert counts == {4, 5, 6, 7, 8}
    walls = [o for s in hard["train-hard"] for o in s.obstacles if o.kind == "wall"]
    assert len(walls) >= 10
    for scene in hard["train-hard"]:  # steep: 35-60 deg from square across the street
        heading = math.degrees(math.atan2(scene.goal[1] - scene.start.y_mean, scene.goal[0]))
        for w in (o for o in scene.obstacles if o.kind == "wall"):
            assert 35.0 - 1e-6 <= abs(w.yaw_deg - heading) <= 60.0 + 1e-6


def test_hard_layouts_have_rows_and_fields_of_thin_columns(hard):
    rows = fields = 0
    for scene in hard["train-hard"] + hard["test-hard"]:
        along, across = _line_frame(scene)
        thin = [(along(o), across(o)) for o in scene.obstacles
                if o.kind == "column" and o.radius <= 0.25]
        assert len(thin) >= 2, scene.name
        pairs = [(abs(a - b), abs(c - d)) for i, (a, c) in enumerate(thin) for b, d in thin[i + 1:]]
        # a field: two columns side by side across the line; a slalom row: columns 3-5 m
        # apart along it, 1.2-3 m apart across it (on alternate sides)
        field = any(da < 1.0 and dc >= 2.0 for da, dc in pairs)
        fields += field
        rows += not field and any(2.9 <= da <= 5.1 and 1.1 <= dc <= 3.1 for da, dc in pairs)
    assert rows >= 50 and fields >= 50


def test_hard_layouts_crowd_the_start_and_the_goal(hard):
    for scene in hard["train-hard"] + hard["test-hard"]:
        start = (scene.start.x, scene.start.y_mean)
        assert min(_distance(o, *start) for o in scene.obstacles) <= 7.5, scene.name
        assert min(_distance(o, *scene.goal[:2]) for o in scene.obstacles) <= 6.5, scene.name


def test_hard_layouts_are_flyable(hard):
    """Start and goal clear of every obstacle by half the standard generator's narrowest gap,
    and at every cross-section between them a gap at least that wide (checked here
    independently of the generator's own corridor check, from the obstacles' shapes)."""
    for scene in hard["train-hard"] + hard["test-hard"]:
        half = scene.street_width / 2
        start = (scene.start.x, scene.start.y_mean)
        assert abs(start[1]) <= half - MIN_GAP and abs(scene.goal[1]) <= half - MIN_GAP
        for point in (start, scene.goal[:2]):
            assert min(_distance(o, *point) for o in scene.obstacles) >= MIN_GAP / 2
        x, y = np.meshgrid(np.arange(start[0], scene.goal[0], 0.25),
                           np.linspace(-half, half, int(2 * half / 0.05) + 1), indexing="ij")
        inside = np.zeros(x.shape, bool)
        for o in scene.obstacles:
            inside |= _inside(o, x, y)
        widest = _widest_runs(~inside) * (y[0, 1] - y[0, 0])
        assert widest.min() >= MIN_GAP, (scene.name, x[widest.argmin(), 0])


def _line_frame(scene: Scene):
    (sx, sy), (gx, gy) = (scene.start.x, scene.start.y_mean), scene.goal[:2]
    length = math.hypot(gx - sx, gy - sy)
    ux, uy = (gx - sx) / length, (gy - sy) / length

    def along(o: Obstacle) -> float:
        return (o.center[0] - sx) * ux + (o.center[1] - sy) * uy

    def across(o: Obstacle) -> float:
        return -(o.center[0] - sx) * uy + (o.center[1] - sy) * ux

    return along, across


def _local(o: Obstacle, x, y):
    c, s = math.cos(math.radians(o.yaw_deg)), math.sin(math.radians(o.yaw_deg))
    dx, dy = x - o.center[0], y - o.center[1]
    return c * dx + s * dy, -s * dx + c * dy


def _half_extents(o: Obstacle) -> tuple[float, float]:
    return (o.size / 2, o.size / 2) if o.kind == "cube" else (o.thickness / 2, o.length / 2)


def _inside(o: Obstacle, x, y) -> np.ndarray:
    if o.kind == "column":
        return np.hypot(x - o.center[0], y - o.center[1]) <= o.radius
    u, v = _local(o, x, y)
    hx, hy = _half_extents(o)
    return (np.abs(u) <= hx) & (np.abs(v) <= hy)


def _distance(o: Obstacle, x: float, y: float) -> float:
    if o.kind == "column":
        return max(math.hypot(x - o.center[0], y - o.center[1]) - o.radius, 0.0)
    u, v = _local(o, x, y)
    hx, hy = _half_extents(o)
    return math.hypot(max(abs(u) - hx, 0.0), max(abs(v) - hy, 0.0))


def _widest_runs(free: np.ndarray) -> np.ndarray:
    """Per row, the length of the longest run of True, in samples less one (a width)."""
    index = np.arange(free.shape[1])
    last_blocked = np.maximum.accumulate(np.where(free, -1, index), axis=1)
    return np.maximum(index - last_blocked - 1, 0).max(axis=1)


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_scene_file_round_trip(tmp_path, suffix):
    scene = generate("train", 3)
    path = tmp_path / f"s{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(scene.to_dict()))
    else:
        path.write_text(_to_toml(scene.to_dict()))
    assert load_scene(path) == scene


def test_documented_example_loads(tmp_path):
    example = re.search(r"```json\n(.*?)```", DOCS.read_text(), re.S).group(1)
    path = tmp_path / "example.json"
    path.write_text(example)
    scene = load_scene(path)
    assert [o.kind for o in scene.obstacles] == ["column", "wall"]
    assert scene.start.y_std == 3.0


@pytest.mark.parametrize("change, message", [
    ({"goal": [1, 2]}, "goal must be a list of 3"),
    ({"colour": "red"}, "unknown field"),
    ({"obstacles": [{"kind": "pyramid", "center": [1, 1]}]}, "kind must be one of"),
    ({"obstacles": [{"kind": "column", "center": [1, 1]}]}, "missing field"),
    ({"obstacles": [{"kind": "cube", "center": [1, 1], "size": -1}]}, "size must be > 0"),
    ({"houses": [{"center": [1, 1], "size": [1, 1, float("nan")]}]}, "finite number"),
    ({"version": 99}, "schema version"),
    ({"start": {"z": 9.0}}, "between the ground and the ceiling"),
])
def test_bad_scene_is_a_clear_error(tmp_path, change, message):
    data = {**Scene(goal=(30.0, 0.0, 2.0)).to_dict(), **change}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message) as err:
        load_scene(path)
    assert str(path) in str(err.value)


def test_unreadable_scene_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read scene"):
        load_scene(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(ValueError, match="x.json"):
        load_scene(tmp_path / "x.json")


def _to_toml(d: dict) -> str:
    """A tiny TOML writer for the scene schema (inline tables and arrays)."""

    def value(v):
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, str):
            return json.dumps(v)
        return repr(v)

    return "\n".join(f"{k} = {value(v)}" for k, v in d.items()) + "\n"
