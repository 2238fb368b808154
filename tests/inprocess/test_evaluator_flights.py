"""Test flights in this process and in spawned workers: reproducible, stoppable, baselines and
checkpoints, clear failures."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from dataclasses import replace

import numpy as np
import pytest
import torch
from support.evaluations import REPORT_KEYS, bad_checkpoints

from common.cli import UserError
from common.config import load_config
from common.protocol.checkpoint import (
    CheckpointError,
    checkpoint_path,
    combine,
    list_checkpoints,
    load_policy,
    policy_path,
)
from common.spec import PolicyEnv
from deploy.inprocess import run_in_process
from evaluator import main as cli_main
from evaluator.policy import baseline, from_checkpoint
from evaluator.protocol import (
    EvaluationInterrupted,
    FlightSettings,
    fly,
    run_flights,
)

FAST = FlightSettings(env=PolicyEnv("fast", 40))


def test_two_workers_give_exactly_the_numbers_of_one():
    policy = baseline("untrained", seed=0)  # collides on some flights, reaches the goal on others
    settings = FlightSettings(env=PolicyEnv("fast", 40), epsilon=0.1, seed=3)
    one = run_flights(policy, settings, 12, workers=1, progress=False)
    two = run_flights(policy, settings, 12, workers=2, progress=False)
    assert one == two
    assert [r.index for r in two] == list(range(12))
    assert len({r.outcome for r in one}) > 1, "a test that cannot tell outcomes apart"
    other_seed = run_flights(policy, FlightSettings(env=PolicyEnv("fast", 40), seed=4), 12,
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
    from common.sim.env import QuadNavEnv

    scene = {"version": 1, "goal": [30.0, 0.0, 2.0], "start": {"y_std": 3.0},
             "obstacles": [{"kind": "column", "center": [12.0, 0.0], "radius": 0.4}],
             "houses": [{"center": [10.0, 16.0], "size": [8.0, 8.0, 6.0]}]}
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    settings = FlightSettings(scene=str(tmp_path / "scene.json"), env=PolicyEnv("fast", 40),
                              epsilon=0.3)
    pilot = baseline("untrained").pilot()
    envs = [QuadNavEnv(scene=settings.scene, camera="fast", max_steps=40) for _ in range(2)]
    try:
        in_order = [fly(envs[0], pilot, settings, i) for i in range(4)]
        shuffled = {i: fly(envs[1], pilot, settings, i) for i in (3, 1, 0, 2)}
    finally:
        for env in envs:
            env.close()
    assert in_order == [shuffled[i] for i in range(4)]


def test_a_set_stop_event_abandons_the_flights():
    stop = threading.Event()
    stop.set()
    with pytest.raises(EvaluationInterrupted):
        run_flights(baseline("navigator"), FAST, 5, stop=stop, progress=False)


WORKERS_THAT_DIE = """
import multiprocessing, sys, threading
from common.spec import PolicyEnv
from evaluator.policy import baseline
from evaluator.protocol import EvaluationInterrupted, FlightSettings, run_flights
multiprocessing.get_context("spawn").set_executable(sys.argv[1])
stop = threading.Event()
threading.Timer(2.0, stop.set).start()
try:
    run_flights(baseline("untrained"), FlightSettings(env=PolicyEnv("fast")), 4, 2, stop=stop,
                progress=False)
except EvaluationInterrupted:
    print("stopped")
"""


def test_workers_that_die_before_starting_leave_the_evaluation_stoppable(tmp_path):
    """Ctrl-C reaches a pool's workers too, and may end them before they have read their
    start-up data; the parent must still answer its stop (it once blocked for ever writing
    the weights into a dead child's pipe)."""
    python = tmp_path / "python"  # the interpreter, but a pool worker exits at once
    python.write_text(f'#!/bin/sh\ncase "$*" in *--multiprocessing-fork*) exit 1;; esac\n'
                      f'exec {sys.executable} "$@"\n')
    python.chmod(0o755)
    child = subprocess.Popen([sys.executable, "-c", WORKERS_THAT_DIE, str(python)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = child.communicate(timeout=60)
    finally:
        child.kill()
        child.wait()
    assert child.returncode == 0, err
    assert out.strip() == "stopped"


def test_navigator_baseline_collides_on_the_test_split():
    results = run_flights(baseline("navigator"), FAST, 8, progress=False)
    assert sum(r.outcome == "collision" for r in results) >= 6  # README: 100 % on 200 flights
    # the first obstacle stands on the straight line to the goal: the navigator hits it
    assert {r.hit for r in results if r.outcome == "collision"} <= {"column", "cube", "wall"}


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
    assert (policy.env.camera, policy.env.max_steps) == ("fast", 40)  # the smoke preset's
    assert policy.weights_version >= 1
    assert cli_main.EvalOptions().settings_for(policy).env.camera == "fast"
    assert cli_main.EvalOptions(camera="default").settings_for(policy).env.camera == "default"


def test_an_exported_policy_flies_like_its_checkpoint_and_cannot_resume(smoke_run_dir,
                                                                         tmp_path):
    from common.protocol import checkpoint as ckpt
    from learner.checkpoint import main as checkpoint_tool

    full = smoke_run_dir / "checkpoints" / "flights-000003.pt"
    run = tmp_path / "run"
    exported = ckpt.checkpoint_path(run, 3)
    assert checkpoint_tool(["export", str(full), str(exported)]) == 0
    assert exported.stat().st_size < 0.4 * full.stat().st_size  # no target, no Adam state
    a, b = from_checkpoint(full), from_checkpoint(exported)
    assert (b.flights_trained, b.env, b.weights_version) == (
        a.flights_trained, a.env, a.weights_version)
    assert all(np.array_equal(a.weights[k], b.weights[k]) for k in a.weights)
    with pytest.raises(CheckpointError, match="cannot resume training"):
        ckpt.resume_state(exported)
    assert checkpoint_tool(["export", str(tmp_path / "nope.pt"), str(tmp_path / "x.pt")]) == 2


def test_bad_checkpoints_are_refused_naming_the_file(smoke_run_dir, tmp_path, capsys):
    for name in bad_checkpoints(smoke_run_dir / "checkpoints" / "flights-000003.pt", tmp_path):
        with pytest.raises(CheckpointError, match=name):
            from_checkpoint(tmp_path / name)
        with pytest.raises(SystemExit) as exit_info:
            cli_main.main(["--ckpt", str(tmp_path / name), "--flights", "2"])
        assert exit_info.value.code == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and name in err[0] and err[0].startswith("evaluator: error:"), err


def test_bad_scene_file_exits_2(tmp_path, capsys):
    (tmp_path / "scene.json").write_text("{not json")
    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--baseline", "navigator", "--scene", str(tmp_path / "scene.json")])
    assert exit_info.value.code == 2
    assert "scene.json" in capsys.readouterr().err


def test_baseline_report(tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--baseline", "navigator", "--flights", "4", "--workers", "1",
                       "--camera", "fast", "--out", str(tmp_path), "--no-progress"])
    assert exit_info.value.code == 0
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["checkpoint"] == "baseline:navigator" and data["flights_trained"] == 0
    assert REPORT_KEYS <= set(data) and len(data["evaluations"]) == 1
    assert data["max_steps"] == 150 and data["camera"] == "fast"
    assert sum(data["collision_by_hit"].values()) == pytest.approx(data["collision_rate"])
    assert "Why flights failed" in (tmp_path / "report.md").read_text()


def test_an_ensemble_is_a_checkpoint_and_those_before_it_flying_as_one(smoke_run_dir,
                                                                        tmp_path):
    first, last = list_checkpoints(smoke_run_dir)[-2:]
    assert cli_main.ensemble_files(last, 2) == [[first, last]]
    assert cli_main.ensemble_files(smoke_run_dir, 2)[-1] == [first, last]
    assert cli_main.ensemble_files(last, 1) == [[last]]
    too_few = len(list_checkpoints(smoke_run_dir)) + 1
    before_first = too_few - 3  # `first` is the second to last
    with pytest.raises(UserError, match=f"saved before {first.name} in .*; it has {before_first}"):
        cli_main.ensemble_files(first, too_few)
    for path, k in [(smoke_run_dir, too_few), (tmp_path / "x.pt", 2),
                    (smoke_run_dir / "checkpoints" / "flights-999999.pt", 2)]:
        with pytest.raises(UserError):
            cli_main.ensemble_files(path, k)

    a, b, both = from_checkpoint(first), from_checkpoint(last), from_checkpoint(first, last)
    assert both.name == f"{b.name}#ensemble-2"
    assert (both.flights_trained, both.weights_version) == (b.flights_trained, b.weights_version)
    x = torch.rand(3, 4, 80, 80)
    with torch.no_grad():
        torch.testing.assert_close(both.network()(x), (a.network()(x) + b.network()(x)) / 2)
    one, other = load_policy(first), load_policy(last)
    with pytest.raises(ValueError, match="cannot fly as one"):
        combine([replace(one, env=replace(one.env, camera="default")), other])

    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--ckpt", str(last), "--ensemble", "2", "--flights", "3", "--workers",
                       "1", "--out", str(tmp_path / "out"), "--no-progress"])
    assert exit_info.value.code == 0
    data = json.loads((tmp_path / "out" / "report.json").read_text())
    assert data["checkpoint"] == both.name and data["flights"] == 3
    assert data["flights_trained"] == b.flights_trained and data["camera"] == "fast"

    # flown by mean - k std: named so; one network has no spread to be averse to
    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--ckpt", str(last), "--ensemble", "2", "--pessimism", "1", "--flights",
                       "2", "--workers", "1", "--out", str(tmp_path / "p"), "--no-progress"])
    assert exit_info.value.code == 0
    data = json.loads((tmp_path / "p" / "report.json").read_text())
    assert data["checkpoint"] == f"{both.name}#pessimism=1" and data["flights"] == 2
    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--ckpt", str(last), "--pessimism", "1", "--flights", "2",
                       "--out", str(tmp_path / "one"), "--no-progress"])
    assert exit_info.value.code == 2 and not (tmp_path / "one").exists()


def test_an_ensemble_takes_the_policy_snapshots_before_its_checkpoint(tmp_path):
    """With `policy_every`, a checkpoint's ensemble is made of it and the networks saved just
    before it, snapshots or checkpoints, in training order."""
    run_dir = tmp_path / "run"
    run = run_in_process(replace(load_config("smoke"), policy_every=1), run_dir, actors=1,
                         namespace="snapshots", timeout=120)
    assert run.finished
    policies = [policy_path(run_dir, n) for n in (1, 2, 4, 5)]
    third, last = checkpoint_path(run_dir, 3), checkpoint_path(run_dir, 6)
    assert all(p.is_file() for p in policies) and list_checkpoints(run_dir) == [third, last]
    assert cli_main.ensemble_files(last, 3) == [[policies[2], policies[3], last]]
    assert cli_main.ensemble_files(last, 4) == [[third, policies[2], policies[3], last]]
    assert cli_main.ensemble_files(run_dir, 3) == [[*policies[:2], third],
                                                   [*policies[2:], last]]
    assert cli_main.ensemble_files(policies[1], 2) == [policies[:2]]
    with pytest.raises(UserError, match="an ensemble of 3 needs 2 networks saved before"):
        cli_main.ensemble_files(policies[1], 3)

    with pytest.raises(SystemExit) as exit_info:
        cli_main.main(["--ckpt", str(last), "--ensemble", "3", "--flights", "2", "--workers",
                       "1", "--no-progress"])
    assert exit_info.value.code == 0
    data = json.loads((run_dir / "eval-ensemble3" / "report.json").read_text())
    assert data["checkpoint"] == f"{last.resolve()}#ensemble-3" and data["flights"] == 2
