"""Scenes: procedural layouts, the train/test split, the file schema."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from common.sim.scene import Scene, generate, load_scene, place_id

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
