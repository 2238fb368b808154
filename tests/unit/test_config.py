"""Presets and config files (common/config.py)."""

from __future__ import annotations

import dataclasses

import pytest

from common import config
from common.config import load_config

ABLATION_DIR = config.PRESET_DIR.parents[1] / "docs" / "ablations"


def test_quickstart_is_taught_for_200_flights():
    quick, taught = load_config("quickstart"), load_config("taught")
    assert (quick.flights, quick.checkpoint_every, quick.networks) == (200, 100, 1)
    assert {**quick.to_dict(), "flights": taught.flights, "checkpoint_every":
            taught.checkpoint_every, "networks": taught.networks} == taught.to_dict()


def test_taught_is_improved_with_the_planner_teaching_as_its_runs_were():
    """The `taught` preset's figures are the ten runs of `demo-pretrain` with `demo-updates`,
    `lr-decay` and `networks-3` on top (docs/results.md): it must stay the configuration they
    trained with; `one-network` gives back the one before the three networks, the reference of
    those ten, and `no-lr-decay` the one before the decay, the reference of that one's ten."""
    taught = load_config("taught")
    updates = load_config("improved", ABLATION_DIR / "demo-updates.toml").demo_updates
    lr_end = load_config("improved", ABLATION_DIR / "lr-decay.toml").lr_end
    networks = load_config("improved", ABLATION_DIR / "networks-3.toml").networks
    runs = dataclasses.replace(load_config("improved", ABLATION_DIR / "demo-pretrain.toml"),
                               demo_updates=updates, lr_end=lr_end, networks=networks)
    assert taught == runs == load_config("taught", ABLATION_DIR / "networks-3.toml")
    assert (taught.flights, taught.demo_steps, taught.demo_updates, taught.demo_fraction,
            taught.demo_loss, taught.lr, taught.lr_end, taught.networks) == (
                300, 3000, 3000, 0.5, 1.0, 5e-4, 5e-5, 3)
    one = load_config("taught", ABLATION_DIR / "one-network.toml")
    assert one == dataclasses.replace(runs, networks=1)
    before = load_config("taught", ABLATION_DIR / "no-lr-decay.toml")
    assert before == dataclasses.replace(one, lr_end=0.0)


def test_extends_chains_and_a_loop_is_an_error(tmp_path, monkeypatch):
    monkeypatch.setattr(config, "PRESET_DIR", tmp_path)
    (tmp_path / "base.toml").write_text("lr = 0.001\nflights = 7\n")
    (tmp_path / "mid.toml").write_text('extends = "base"\nflights = 9\n')
    (tmp_path / "top.toml").write_text('extends = "mid"\nn_step = 2\n')
    cfg = load_config("top")
    assert (cfg.lr, cfg.flights, cfg.n_step) == (0.001, 9, 2)
    (tmp_path / "a.toml").write_text('extends = "b"\n')
    (tmp_path / "b.toml").write_text('extends = "a"\n')
    with pytest.raises(ValueError, match="loop: a -> b -> a"):
        load_config("a")
    (tmp_path / "bad.toml").write_text("extends = 3\n")
    with pytest.raises(ValueError, match="extends must be a preset name"):
        load_config("bad")
    (tmp_path / "lost.toml").write_text('extends = "nowhere"\n')
    with pytest.raises(ValueError, match="unknown preset 'nowhere'"):
        load_config("lost")


def test_the_reward_is_the_papers_by_default_and_its_changes_checked(tmp_path):
    for preset in config.preset_names():
        cfg = load_config(preset)
        assert (cfg.clearance_penalty, cfg.collision_penalty) == (0.0, 50.0), preset
    good = tmp_path / "c.toml"
    good.write_text("clearance_penalty = 2\nclearance_margin = 0.8\ncollision_penalty = 100\n")
    cfg = load_config("improved", good)
    assert (cfg.clearance_penalty, cfg.clearance_margin, cfg.collision_penalty) == (2.0, 0.8,
                                                                                    100.0)
    for text, name in (("clearance_penalty = -1.0\n", "clearance_penalty"),
                       ("clearance_margin = 0.0\n", "clearance_margin"),
                       ("collision_penalty = 0.0\n", "collision_penalty"),
                       ("collision_penalty = inf\n", "collision_penalty")):
        (tmp_path / "bad.toml").write_text(text)
        with pytest.raises(ValueError, match=name):
            load_config("improved", tmp_path / "bad.toml")


ABLATIONS = sorted((config.PRESET_DIR.parents[1] / "docs" / "ablations").glob("*.toml"))


def test_the_ablation_files_are_found():
    assert len(ABLATIONS) >= 20


@pytest.mark.parametrize("path", ABLATIONS, ids=lambda p: p.stem)
def test_each_ablation_file_sets_known_fields_on_improved_and_is_documented(path):
    """Every `docs/ablations/*.toml` loads on top of `improved` (the sweeps' `--config`), each of
    its fields takes the value the file gives, and the results pages name it."""
    cfg = load_config("improved", path)
    for key, value in config._read_toml(path).items():
        assert getattr(cfg, key) == value, key
    assert path.read_text().startswith("#"), "an ablation file says what it changes and why"
    docs = path.parents[1]
    pages = (docs / "results.md").read_text() + (docs / "results-history.md").read_text()
    assert f"`{path.stem}`" in pages or path.name in pages


def test_sticky_actions_are_off_by_default_and_a_probability_below_1(tmp_path):
    assert all(load_config(preset).sticky_actions == 0.0 for preset in config.preset_names())
    for value, ok in ((0.25, True), (0.0, True), (1.0, False), (-0.1, False)):
        (tmp_path / "s.toml").write_text(f"sticky_actions = {value}\n")
        if ok:
            assert load_config("improved", tmp_path / "s.toml").sticky_actions == value
        else:
            with pytest.raises(ValueError, match="sticky_actions must be in"):
                load_config("improved", tmp_path / "s.toml")


@pytest.mark.parametrize("name", ["hard_fraction", "demo_fraction", "demo_hard_fraction"])
def test_a_share_of_the_flights_is_off_by_default_and_within_0_and_1(tmp_path, name):
    assert getattr(load_config("improved"), name) == 0.0
    assert getattr(load_config("taught"), name) == (0.5 if name == "demo_fraction" else 0.0)
    for value, ok in ((0.25, True), (1.0, True), (-0.1, False), (1.5, False)):
        planner = "demo_fraction = 0.5\n" if name == "demo_hard_fraction" else ""
        (tmp_path / "s.toml").write_text(f"{name} = {value}\n{planner}")
        if ok:
            assert getattr(load_config("improved", tmp_path / "s.toml"), name) == value
        else:
            with pytest.raises(ValueError, match=f"{name} must be in"):
                load_config("improved", tmp_path / "s.toml")


def test_the_planners_hard_layouts_need_the_planners_flights(tmp_path):
    (tmp_path / "s.toml").write_text("demo_hard_fraction = 0.5\n")
    with pytest.raises(ValueError, match="demo_hard_fraction needs the planner's flights"):
        load_config("improved", tmp_path / "s.toml")
    for planner in ("demo_steps = 3000", "demo_fraction = 0.25"):
        (tmp_path / "s.toml").write_text(f"demo_hard_fraction = 0.5\n{planner}\n")
        assert load_config("improved", tmp_path / "s.toml").demo_hard_fraction == 0.5


def test_the_pre_training_phase_is_off_by_default_and_not_negative(tmp_path):
    assert load_config("improved").demo_steps == 0
    (tmp_path / "s.toml").write_text("demo_steps = 3000\n")
    assert load_config("improved", tmp_path / "s.toml").demo_steps == 3000
    (tmp_path / "s.toml").write_text("demo_steps = -1\n")
    with pytest.raises(ValueError, match="demo_steps must be >= 0"):
        load_config("improved", tmp_path / "s.toml")


def test_pre_training_updates_need_the_planners_phase_and_paced_actors(tmp_path):
    assert (load_config("improved").demo_updates, load_config("taught").demo_updates) == (0, 3000)
    (tmp_path / "s.toml").write_text("demo_updates = 1000\n")
    assert load_config("taught", tmp_path / "s.toml").demo_updates == 1000
    for preset, extra in (("improved", ""), ("taught", "pace_actors = false\n")):
        (tmp_path / "s.toml").write_text("demo_updates = 3000\n" + extra)
        with pytest.raises(ValueError, match="demo_updates needs demo_steps > 0 and pace"):
            load_config(preset, tmp_path / "s.toml")


def test_target_copies_in_the_pre_training_need_its_updates_and_a_copied_target(tmp_path):
    assert load_config("taught").demo_target_every == 0  # taught holds the target (measured so)
    (tmp_path / "s.toml").write_text("demo_target_every = 1000\n")
    assert load_config("taught", tmp_path / "s.toml").demo_target_every == 1000
    for preset, text in (("improved", "demo_target_every = 1000\n"),
                         ("taught", "demo_target_every = 1000\ntarget_tau = 0.005\n"),
                         ("taught", "demo_target_every = -1\n")):
        (tmp_path / "s.toml").write_text(text)
        with pytest.raises(ValueError, match="demo_target_every"):
            load_config(preset, tmp_path / "s.toml")
