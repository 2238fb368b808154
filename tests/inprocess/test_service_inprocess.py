"""The whole actor/learner loop inside one process, over the in-memory transport."""

from __future__ import annotations

import collections
import dataclasses
import json
import threading

import msgpack
import numpy as np
import pytest
from support.waits import wait_for

from actors.actor import Actor
from common.config import load_config
from common.network import QNetwork, named_arrays
from common.protocol import checkpoint as ckpt
from common.protocol import routes, wire
from common.schedule import ReplayRatio
from common.spec import NO_ACTION, NUM_ACTIONS, PolicyEnv
from common.transport.memory import InMemoryBus, InMemoryTransport
from deploy.inprocess import run_in_process
from learner.service import Learner
from learner.trainer import Trainer


def run_cluster(tmp_path, cfg, actors=2):
    """`deploy.inprocess.run_in_process`, waiting at the end for the actors (still flying) to
    take the learner's newest weights; returns the learner, the actors and how many actors
    the learner saw alive when training ended."""
    alive_seen = []

    def before_stop(learner, team):
        alive_seen.append(learner.stats()["actors_alive"])
        wait_for(lambda: all(a.stats.weights_version == learner.weights.version for a in team),
                 30, "every actor to run the newest weights")

    run = run_in_process(cfg, tmp_path, actors=actors, namespace="t", timeout=120,
                         before_stop=before_stop)
    return run.learner, run.actors, alive_seen[0] if alive_seen else None


def test_in_process_cluster_trains_and_accounts_for_every_transition(tmp_path):
    cfg = load_config("smoke")
    learner, team, alive = run_cluster(tmp_path, cfg)
    assert learner.finished, "the smoke preset's flights were not done in time"
    stats = json.loads((tmp_path / "learner_stats.json").read_text())
    sent = sum(a.stats.transitions_sent for a in team)
    assert stats["transitions_received"] == sent > 0
    assert stats["transitions_lost"] == 0 and stats["transitions_dropped"] == 0
    assert stats["messages_rejected"] == 0
    assert stats["flights"] >= cfg.flights
    assert stats["weights_version"] > 1
    assert alive == 2
    # the replay ratio: never more updates than 1 per update_every trainable env steps
    assert 0 < stats["updates"] <= stats["trainable_steps"] // cfg.update_every
    assert all(a.stats.weights_version == stats["weights_version"] for a in team)
    # checkpoints every checkpoint_every flights, loadable with weights_only=True
    names = [p.name for p in ckpt.list_checkpoints(tmp_path)]
    assert "flights-000003.pt" in names and "flights-000006.pt" in names
    state = ckpt.load_checkpoint(ckpt.list_checkpoints(tmp_path)[-1])
    assert state["counters"]["updates"] == stats["updates"]
    # training curves for people who watch runs, as TensorBoard event files
    tags = tensorboard_tags(tmp_path / "tensorboard")
    assert {"train/loss", "train/q_mean", "train/epsilon", "actor/episode_return",
            "actor/steps_per_s", "transport/transitions_lost"} <= tags


def test_a_dueling_cluster_trains_and_its_actors_fly_its_weights(tmp_path):
    cfg = dataclasses.replace(load_config("smoke"), dueling=True)
    learner, team, _ = run_cluster(tmp_path, cfg)
    assert learner.finished
    stats = learner.stats()
    assert stats["messages_rejected"] == 0 and stats["updates"] > 0
    assert all(a.stats.weights_version == stats["weights_version"] > 1 for a in team)
    assert all(a.model.dueling for a in team)
    assert ckpt.load_policy(ckpt.list_checkpoints(tmp_path)[-1]).network().dueling


def test_a_flight_state_cluster_trains_and_its_policy_flies_with_the_flight_state(tmp_path):
    from evaluator.policy import from_checkpoint
    from evaluator.protocol import FlightSettings, run_flights

    cfg = dataclasses.replace(load_config("smoke"), flight_state=True)
    learner, team, _ = run_cluster(tmp_path, cfg)
    assert learner.finished and learner.stats()["updates"] > 0
    assert all(a.model.flight_state for a in team)
    assert learner.replay.sample(64).obs_state.any()  # what the actors sent, not zeros
    path = ckpt.list_checkpoints(tmp_path)[-1]
    assert ckpt.load_policy(path).flight_state
    assert ckpt.load_policy(path).card()["flight_state"]["name"] == "flight_state"
    flights = run_flights(from_checkpoint(path), FlightSettings(env=PolicyEnv("fast", 20)), 2,
                          progress=False)
    assert len(flights) == 2


def test_a_cluster_of_several_networks_flies_them_as_one_in_training_and_evaluation(tmp_path):
    from common.ensemble import QEnsemble, members_of
    from evaluator.policy import from_checkpoint
    from evaluator.protocol import FlightSettings, run_flights

    cfg = dataclasses.replace(load_config("smoke"), networks=2)
    learner, team, _ = run_cluster(tmp_path, cfg)
    assert learner.finished and learner.stats()["messages_rejected"] == 0
    assert all(isinstance(a.model, QEnsemble) and len(members_of(a.model)) == 2 for a in team)
    assert all(a.stats.weights_version == learner.weights.version > 1 for a in team)
    path = ckpt.list_checkpoints(tmp_path)[-1]
    assert ckpt.load_policy(path).networks == 2
    flights = run_flights(from_checkpoint(path), FlightSettings(env=PolicyEnv("fast", 20)), 2,
                          progress=False)
    assert len(flights) == 2


def test_a_resetting_cluster_resets_once_before_its_last_flight_and_counts_it(tmp_path):
    cfg = dataclasses.replace(load_config("smoke"), reset_every=3)  # of its 6 flights
    learner, team, _ = run_cluster(tmp_path, cfg)
    assert learner.finished and learner.trainer.resets == 1  # at 3; none at the last, 6
    assert learner.stats()["resets"] == 1
    last = ckpt.load_checkpoint(ckpt.list_checkpoints(tmp_path)[-1])
    assert last["counters"]["resets"] == 1
    assert all(a.stats.weights_version == learner.weights.version for a in team)


def tensorboard_tags(log_dir) -> set[str]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir))
    acc.Reload()
    return set(acc.Tags()["scalars"])


def test_learner_counts_gaps_and_rejects_bad_messages(tmp_path):
    cfg = dataclasses.replace(load_config("smoke"), flights=10**6)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace="g")
    learner.start()
    sender = InMemoryTransport(bus)

    def batch(seq, first=True, n=3, episode=0, actor=1):
        return wire.encode(wire.TransitionBatch(
            actor=actor, seq=seq, episode=episode,
            first_frame=np.zeros((80, 80), np.uint8) if first else None,
            frames=np.ones((n, 80, 80), np.uint8), actions=np.zeros(n, np.uint8),
            rewards=np.zeros(n, np.float32), terminated=np.zeros(n, bool),
            truncated=np.zeros(n, bool)))

    try:
        key = routes.TRANSITIONS.key("g", 1)
        sender.publish(key, batch(0))
        sender.publish(key, batch(5, first=False))  # seq 3, 4 lost; this one is unusable
        sender.publish(key, batch(8, first=False))  # same broken episode: dropped too
        sender.publish(key, batch(11, first=True, episode=1))  # a new episode: usable
        sender.publish(key, b"\x00garbage")
        sender.publish(key, batch(14, first=True, actor=2))  # actor 2's batch on 1's key
        sender.publish(routes.EPISODES.key("g", 1), b"\xc1")
        sender.publish(routes.EVAL_REPORTS.key("g"), wire.encode(wire.EvalReport(
            checkpoint="x.pt", flights_trained=100, metrics={"collision_rate": 0.25})))
        learner.close()
        assert "eval/collision_rate" in tensorboard_tags(tmp_path / "tensorboard")
        s = learner.stats()
        assert s["transitions_received"] == 12
        assert s["transitions_lost"] == 2
        assert s["transitions_dropped"] == 6
        assert s["messages_rejected"] == 3
        assert s["rejected_by_reason"] == {"garbage": 2, "value": 1}
        assert s["replay_size"] == 0 or s["replay_size"] <= 6
    finally:
        sender.close()


def test_a_finished_runs_last_checkpoint_is_that_of_its_flights(tmp_path):
    """A flight that ends after the run's last one (another actor's) is counted, but the
    run's last checkpoint is still named by its flights, written once, at the end."""
    cfg = dataclasses.replace(load_config("smoke"), flights=2, checkpoint_every=1)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace="f")
    learner.start()
    sender = InMemoryTransport(bus)
    try:
        for seq, actor in ((0, 1), (0, 2), (1, 1)):  # three one-step flights
            flight = dataclasses.replace(_batch(n=1, seq=seq, actor=actor), episode=seq,
                                         terminated=np.ones(1, bool))
            sender.publish(routes.TRANSITIONS.key("f", actor), wire.encode(flight))
        wait_for(lambda: learner.stats()["flights"] == 3, 10, "the three flights counted")
        learner.run(threading.Event())  # done at once: 3 >= 2 flights
        assert learner.finished
        learner.close()
    finally:
        sender.close()
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == ["flights-000001.pt",
                                                                 "flights-000002.pt"]
    last = ckpt.load_checkpoint(ckpt.checkpoint_path(tmp_path, 2))
    assert last["flights"] == 2 and last["counters"]["flights"] == 3


@pytest.mark.parametrize("preset", ["paper", "improved", "taught", "quickstart", "smoke"])
def test_presets_load(preset):
    cfg = load_config(preset)
    if preset in ("paper", "smoke"):  # the paper's exploration (§III-C)
        assert cfg.eps_start == 0.1 and cfg.eps_end == 0.001
    if preset == "paper":
        assert (cfg.update_every, cfg.target_every, cfg.flights) == (50, 500, 500)
        assert not (cfg.double_dqn or cfg.huber or cfg.pace_actors) and cfg.n_step == 1
    if preset in ("improved", "taught", "quickstart"):  # docs/results.md: what made it learn
        assert (cfg.update_every, cfg.n_step, cfg.pace_actors) == (2, 3, True)
    if preset in ("taught", "quickstart"):  # the planner teaches (docs/results.md)
        assert (cfg.demo_steps, cfg.demo_fraction, cfg.demo_loss) == (3000, 0.5, 1.0)


def test_policy_snapshots_fall_between_the_checkpoints(tmp_path):
    """Every `policy_every` flights the learner writes the flying network alone, except at a
    checkpoint's flight and the run's last: a policy file that flies, and cannot resume."""
    cfg = dataclasses.replace(load_config("smoke"), flights=7, checkpoint_every=3,
                              policy_every=2)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace="p")
    learner.start()
    sender = InMemoryTransport(bus)
    try:
        for seq in range(7):  # seven one-step flights
            flight = dataclasses.replace(_batch(n=1, seq=seq), episode=seq,
                                         first_frame=np.zeros((80, 80), np.uint8),
                                         terminated=np.ones(1, bool))
            sender.publish(routes.TRANSITIONS.key("p", 1), wire.encode(flight))
        wait_for(lambda: learner.stats()["flights"] == 7, 10, "the seven flights counted")
        learner.run(threading.Event())  # done at once
        learner.close()
    finally:
        sender.close()
    assert [f"{p.parent.name}/{p.name}" for p in ckpt.list_networks(tmp_path)] == [
        "policies/flights-000002.pt", "checkpoints/flights-000003.pt",
        "policies/flights-000004.pt", "checkpoints/flights-000006.pt",
        "checkpoints/flights-000007.pt"]
    snapshot = ckpt.policy_path(tmp_path, 4)
    flies = ckpt.load_policy(snapshot)
    assert (flies.flights_trained, flies.env_steps) == (4, 4)
    assert set(ckpt.load_checkpoint(snapshot)) >= {"online", "config", "weights_version"}
    with pytest.raises(ckpt.CheckpointError, match="cannot resume"):
        ckpt.resume_state(snapshot)


def test_stopping_behind_a_backlog_ingests_it_and_saves_once(tmp_path, monkeypatch):
    """Stopped while 40 flights wait behind a checkpoint in progress (every flight is a
    milestone), the learner ingests them all, saves no checkpoint per flight, and writes one
    final checkpoint, never two saves at once."""
    from learner import service

    cfg = dataclasses.replace(load_config("smoke"), flights=10**6, checkpoint_every=1)
    gate, saving, overlaps, real_save = threading.Event(), threading.Semaphore(1), [], \
        service.state.save

    def slow_save(*args, **kwargs):
        if not saving.acquire(blocking=False):
            overlaps.append(args[1])
            saving.acquire()
        try:
            gate.wait(30)  # the first save stays in progress until the backlog is queued
            return real_save(*args, **kwargs)
        finally:
            saving.release()

    monkeypatch.setattr(service.state, "save", slow_save)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace="b")
    learner.start()
    sender = InMemoryTransport(bus)
    try:
        for seq in range(40):  # forty one-step flights of actor 1
            flight = dataclasses.replace(_batch(n=1, seq=seq), episode=seq,
                                         first_frame=np.zeros((80, 80), np.uint8),
                                         terminated=np.ones(1, bool))
            sender.publish(routes.TRANSITIONS.key("b", 1), wire.encode(flight))
        closing = threading.Thread(target=learner.close)
        closing.start()
        wait_for(learner._closing.is_set, 10, "close to tell the ingest thread")
        gate.set()
        closing.join(30)
        assert not closing.is_alive()
    finally:
        gate.set()
        sender.close()
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == ["flights-000001.pt",
                                                                 "flights-000040.pt"]
    assert overlaps == []
    s = learner.stats()
    assert s["flights"] == 40 and s["transitions_received"] == 40
    assert ckpt.load_checkpoint(ckpt.checkpoint_path(tmp_path, 40))["counters"]["flights"] == 40


def _batch(n=3, seq=0, actor=1) -> wire.TransitionBatch:
    return wire.TransitionBatch(
        actor=actor, seq=seq, episode=0, first_frame=np.zeros((80, 80), np.uint8),
        frames=np.ones((n, 80, 80), np.uint8), actions=np.zeros(n, np.uint8),
        rewards=np.zeros(n, np.float32), terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool))


def _tamper(**changes) -> bytes:
    m = msgpack.unpackb(wire.encode(_batch()), raw=False)
    return msgpack.packb({**m, **changes}, use_bin_type=True)


MALFORMED = {
    "garbage": (b"\x93\xff\x00garbage", "garbage"),
    "truncated": (wire.encode(_batch())[:5000], "garbage"),
    # a transitions message on the episodes key is also rejected, as the wrong kind
    "wrong version": (_tamper(v=wire.SCHEMA_VERSIONS["transitions"] + 1), "version", "kind"),
    "wrong shape": (_tamper(frames=b"\x01" * 6000), "shape", "kind"),
    "NaN reward": (_tamper(rewards=np.array([0, np.nan, 0], "<f4").tobytes()), "value", "kind"),
    "oversized": (msgpack.packb({"v": wire.SCHEMA_VERSIONS["transitions"], "kind": "transitions",
                                 "frames": bytes(2 << 20)}, use_bin_type=True), "oversized"),
}


@pytest.mark.parametrize("kind", list(MALFORMED))
def test_every_malformed_message_kind_is_rejected_and_counted(tmp_path, kind):
    payload, reason, *on_episodes = MALFORMED[kind]
    cfg = dataclasses.replace(load_config("smoke"), flights=10**6)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace="m")
    learner.start()
    with InMemoryTransport(bus) as sender:
        sender.publish(routes.TRANSITIONS.key("m", 1), payload)
        sender.publish(routes.EPISODES.key("m", 1), payload)
        sender.publish(routes.TRANSITIONS.key("m", 1), wire.encode(_batch(seq=0)))  # still works
    learner.close()
    s = learner.stats()
    assert s["messages_rejected"] == 2
    expected = collections.Counter([reason, *(on_episodes or [reason])])
    assert s["rejected_by_reason"] == dict(expected)
    assert s["transitions_received"] == 3 and s["transitions_lost"] == 0


def test_actor_rejects_bad_weights_and_keeps_flying(tmp_path):
    cfg = load_config("smoke")
    bus = InMemoryBus()
    actor = Actor(cfg, InMemoryTransport(bus), 0, namespace="w", max_episodes=1)
    actor.start()
    try:
        with InMemoryTransport(bus) as learner_side:
            good = wire.Weights(version=3, tensors=named_arrays(QNetwork()), env_steps=0,
                                epsilon=0.1)
            wrong = dict(good.tensors, **{"fc2.bias": np.zeros(7, np.float32)})
            for payload in (b"garbage", wire.encode(good)[:-100],
                            wire.encode(wire.Weights(version=4, tensors=wrong, env_steps=0,
                                                     epsilon=0.1))):
                learner_side.publish(routes.WEIGHTS.key("w"), payload)
            assert actor.stats.weights_rejected == 3
            learner_side.publish(routes.WEIGHTS.key("w"), wire.encode(good))
        stop = threading.Event()
        actor.run(stop)
        assert actor.stats.weights_version == 3
        assert actor.stats.episodes == 1
    finally:
        actor.close()


@pytest.mark.parametrize("hard_fraction", [0.0, 0.5, 1.0])
def test_actor_mixes_hard_layouts_in_by_share(hard_fraction):
    cfg = dataclasses.replace(load_config("smoke"), hard_fraction=hard_fraction)
    actor = Actor(cfg, InMemoryTransport(InMemoryBus()), 0, namespace="h", max_episodes=1)
    try:
        draws = [actor._next_flight() for _ in range(400)]
        if hard_fraction == 0.0:
            assert draws == [None] * 400  # no draw: the actor's random stream is untouched
        else:
            hard = np.mean([d["split"] == "train-hard" for d in draws])
            assert hard == pytest.approx(hard_fraction, abs=0.07)
        with InMemoryTransport(actor.transport.bus) as learner_side:
            actor.start()
            learner_side.publish(routes.WEIGHTS.key("h"), wire.encode(wire.Weights(
                version=1, tensors=named_arrays(QNetwork()), env_steps=0, epsilon=0.1)))
        actor.run(threading.Event())
        assert actor.stats.episodes == 1
        if hard_fraction in (0.0, 1.0):  # the flight flown took its split from the draw
            assert actor.env.split == ("train-hard" if hard_fraction else "train")
    finally:
        actor.close()


def _learner_and_two_flights(tmp_path, namespace: str, **changes) -> tuple[Learner, Actor]:
    """A started learner that never trains and an actor (id 0) that flies two flights of the
    smoke preset with `changes`, on one in-memory bus."""
    cfg = dataclasses.replace(load_config("smoke"), flights=10**6, learning_starts=10**6,
                              **changes)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace=namespace)
    learner.start()
    return learner, Actor(cfg, InMemoryTransport(bus), 0, namespace=namespace, max_episodes=2)


@pytest.mark.parametrize("demo_fraction", [0.0, 0.5, 1.0])
def test_actor_lets_the_planner_fly_a_share_of_its_flights(tmp_path, demo_fraction):
    """A demonstration flight is the planner's from the first step to the last, and reaches
    the learner's replay with its actions as the expert's; without demonstrations there is no
    planner and no draw."""
    learner, actor = _learner_and_two_flights(tmp_path, "d", demo_fraction=demo_fraction)
    planned: list[int] = []
    taken: list[int] = []
    try:
        if demo_fraction == 0.0:
            assert actor.pilot is None
        else:
            state = actor._rng.bit_generator.state
            draws = []
            for _ in range(400):
                assert actor._next_flight() is None  # every flight on `train`
                draws.append(actor._demo)
            assert np.mean(draws) == pytest.approx(demo_fraction, abs=0.07)
            actor._rng.bit_generator.state = state
            act = actor.pilot.act

            def record_plan(*args):
                planned.append(act(*args))
                return planned[-1]

            actor.pilot.act = record_plan
        step = actor.env.step

        def record_step(action):
            taken.append(action)
            return step(action)

        actor.env.step = record_step
        actor.start()
        actor.run(threading.Event())
        wait_for(lambda: learner.ledger.counters.transitions_received == len(taken), 10,
                 "the learner took every transition")
        if demo_fraction != 0.5:  # the figure of who flew both flights
            flown_by = ("recent_planner_collision_rate" if demo_fraction
                        else "recent_collision_rate")
            wait_for(lambda: learner.stats_out.recent()[flown_by] is not None, 10,
                     "the flights' summaries")
        batch = learner.replay.sample(256)
        recent = learner.stats_out.recent()
    finally:
        actor.close()
        learner.close()
    assert actor.stats.episodes == 2
    if demo_fraction == 1.0:  # every step of both flights was the planner's, and labelled so
        assert planned == taken and actor.stats.demo_flights == 2
        assert (batch.experts == batch.actions).all()
        # the training figures are the network's: the planner's flights are apart
        assert recent["recent_collision_rate"] is None
    if demo_fraction == 0.0:
        assert actor.stats.demo_flights == 0 and not planned and (batch.experts == -1).all()
        assert recent["recent_planner_collision_rate"] is None


def test_actor_lets_the_planner_fly_until_the_learner_counts_demo_steps():
    """Pre-training: the planner flies every flight that begins before the learner's weights
    carry `demo_steps` env steps, then the network (no `demo_fraction`) flies all of them."""
    cfg = dataclasses.replace(load_config("smoke"), demo_steps=100)
    actor = Actor(cfg, InMemoryTransport(InMemoryBus()), 0, namespace="p", max_episodes=1)
    try:
        assert actor.pilot is not None
        flown_by = []
        for learner_steps in (0, 99, 100, 5000):
            actor._learner_steps = learner_steps
            actor._next_flight()
            flown_by.append(actor._demo)
        assert flown_by == [True, True, False, False]
    finally:
        actor.close()


@pytest.mark.parametrize("demo_hard_fraction", [0.5, 1.0])
def test_the_planners_flights_take_the_hard_layouts_by_demo_hard_fraction(demo_hard_fraction):
    """`demo_hard_fraction`: the planner's flights (the pre-training phase's and
    `demo_fraction`'s) are on `train-hard` by that share, the network's stay on `train`
    (no `hard_fraction`); the first flight flown takes the split drawn for it."""
    cfg = dataclasses.replace(load_config("smoke"), demo_steps=100, demo_fraction=0.5,
                              demo_hard_fraction=demo_hard_fraction)
    actor = Actor(cfg, InMemoryTransport(InMemoryBus()), 0, namespace="dh", max_episodes=1)
    try:
        flights = {True: [], False: []}  # the planner's, the network's
        for learner_steps in (0,) * 200 + (5000,) * 400:  # the phase, then demo_fraction's
            actor._learner_steps = learner_steps
            split = actor._next_flight()["split"]
            flights[actor._demo].append(split == "train-hard")
        assert not any(flights[False]) and len(flights[False]) > 150
        assert np.mean(flights[True]) == pytest.approx(demo_hard_fraction, abs=0.07)
        with InMemoryTransport(actor.transport.bus) as learner_side:
            actor.start()
            learner_side.publish(routes.WEIGHTS.key("dh"), wire.encode(wire.Weights(
                version=1, tensors=named_arrays(QNetwork()), env_steps=0, epsilon=0.1)))
        actor.run(threading.Event())
        assert actor.stats.episodes == actor.stats.demo_flights == 1  # within the phase
        if demo_hard_fraction == 1.0:
            assert actor.env.split == "train-hard"
    finally:
        actor.close()


@pytest.mark.parametrize("expert_labels", [0.5, 1.0])
def test_actor_sends_the_planners_advice_on_a_share_of_its_networks_steps(tmp_path,
                                                                          expert_labels):
    """On a labelled step the network (ε-greedy) flies and the transition carries the action
    the planner would have taken at its observation; the learner's replay keeps each with
    its step."""
    learner, actor = _learner_and_two_flights(tmp_path, "x", expert_labels=expert_labels)
    advised: list[int | None] = []
    taken: list[int] = []
    asked = []
    try:
        advise, step = actor.pilot.advise, actor.env.step

        def record_advice():
            asked.append(len(taken))
            advised.append(advise())
            return advised[-1]

        def record_step(action):
            taken.append(action)
            advised.extend([None] * (len(taken) - len(advised)))  # a step not labelled
            return step(action)

        actor.pilot.advise, actor.env.step = record_advice, record_step
        actor.start()
        actor.run(threading.Event())
        wait_for(lambda: learner.ledger.counters.transitions_received == len(taken), 10,
                 "the learner took every transition")
        stored = learner.replay.state_dict()  # one actor: its transitions in step order
    finally:
        actor.close()
        learner.close()
    labelled = [a for a in advised if a is not None]
    assert actor.stats.demo_flights == 0 and actor.stats.expert_labels == len(labelled) > 0
    assert stored["actions"][:len(taken)].tolist() == taken
    assert stored["experts"][:len(taken)].tolist() == [NO_ACTION if a is None else a
                                                      for a in advised]
    if expert_labels == 1.0:  # asked on every step; the network flew, not the planner
        assert asked == list(range(len(taken))) and labelled != taken
    else:
        assert 0 < len(asked) < len(taken)


def test_the_actors_env_takes_the_clearance_shaping_of_the_config():
    cfg = dataclasses.replace(load_config("smoke"), clearance_penalty=2.0, clearance_margin=0.8)
    actor = Actor(cfg, InMemoryTransport(InMemoryBus()), 0, namespace="c", max_episodes=1)
    try:
        assert (actor.env.clearance_penalty, actor.env.clearance_margin) == (2.0, 0.8)
    finally:
        actor.close()


@pytest.mark.parametrize("sticky", [0.0, 0.5])
def test_sticky_actions_repeat_the_last_action_flown_on_a_share_of_the_steps(sticky):
    """With ε 1 the actor chooses uniformly; its env flies each step's choice, or, with
    `sticky_actions`, on about that share of the steps (never a flight's first) the action
    it flew last."""
    cfg = dataclasses.replace(load_config("smoke"), sticky_actions=sticky)
    actor = Actor(cfg, InMemoryTransport(InMemoryBus()), 0, namespace="s", max_episodes=25)
    chosen: list[int] = []
    flown: list[int | None] = []  # None: a reset
    act, step, reset = actor._act, actor.env.step, actor.env.reset

    def record_act(obs, info):
        chosen.append(act(obs, info)[0])
        return chosen[-1], NO_ACTION

    def record_step(action):
        flown.append(action)
        return step(action)

    def record_reset(**kw):
        flown.append(None)
        return reset(**kw)

    actor._act, actor.env.step, actor.env.reset = record_act, record_step, record_reset
    try:
        with InMemoryTransport(actor.transport.bus) as learner_side:
            actor.start()
            learner_side.publish(routes.WEIGHTS.key("s"), wire.encode(wire.Weights(
                version=1, tensors=named_arrays(QNetwork()), env_steps=0, epsilon=1.0)))
        actor.run(threading.Event())
    finally:
        actor.close()
    steps = [(a, flown[i - 1]) for i, a in enumerate(flown) if a is not None]
    assert len(steps) == len(chosen) >= 60 and len(set(chosen)) >= 10
    repeated = [c != a for c, (a, _) in zip(chosen, steps, strict=True)]
    if not sticky:
        assert not any(repeated)
        return
    for c, (a, before) in zip(chosen, steps, strict=True):
        assert a == c or a == before  # the choice, or the action flown last in this flight
    # half the steps but each flight's first, where the last action flown was another (12/13)
    expected = sticky * (1 - flown.count(None) / len(steps)) * 12 / 13
    assert np.mean(repeated) == pytest.approx(expected, abs=0.1)  # its SD: 0.023


@pytest.mark.parametrize("random_warmup", [False, True])
def test_random_warmup_flies_uniform_actions_until_learning_starts(tmp_path, random_warmup):
    """With ε 0 in the schedule, the untrained network alone flies without the warm-up; with
    it, the learner's first weights carry ε 1 and the actor draws its actions uniformly."""
    cfg = dataclasses.replace(load_config("smoke"), eps_start=0.0, eps_end=0.0,
                              learning_starts=10**6, random_warmup=random_warmup)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace="w")
    learner.start()
    actor = Actor(cfg, InMemoryTransport(bus), 0, namespace="w", max_episodes=4)
    taken: list[int] = []
    step = actor.env.step

    def record_step(action):
        taken.append(action)
        return step(action)

    actor.env.step = record_step
    try:
        actor.start()
        assert actor.wait_for_weights(threading.Event())
        assert actor.epsilon() == (1.0 if random_warmup else 0.0)
        actor.run(threading.Event())
    finally:
        actor.close()
        learner.close()
    shares = np.bincount(taken, minlength=NUM_ACTIONS) / len(taken)
    if random_warmup:
        assert len(taken) >= 30 and (shares > 0).sum() >= 10 and shares.max() < 0.3
    else:  # an untrained network's argmax: a few actions, whatever it sees
        assert (shares > 0).sum() <= 6 or shares.max() >= 0.3


def test_replay_rebuilds_exactly_the_stacks_the_env_produced(tmp_path):
    """Frames travel once (actor -> wire -> learner); the replay's stacks are the env's, and
    so are the flight states that go with them."""
    cfg = dataclasses.replace(load_config("smoke"), flights=10**6, learning_starts=10**6,
                              transition_batch=5, flight_state=True)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace="r")
    learner.start()
    actor = Actor(cfg, InMemoryTransport(bus), 0, namespace="r", max_episodes=3)
    seen: list[tuple[np.ndarray, np.ndarray]] = []  # every (obs, flight state), in order
    pairs: set[tuple[bytes, ...]] = set()
    reset, step = actor.env.reset, actor.env.step

    def record_reset(**kw):
        obs, info = reset(**kw)
        seen.append((obs, info["flight_state"]))
        return obs, info

    def record_step(action):
        out = step(action)
        pairs.add((*(a.tobytes() for a in seen[-1]), out[0].tobytes(),
                   out[4]["flight_state"].tobytes()))
        seen.append((out[0], out[4]["flight_state"]))
        return out

    actor.env.reset, actor.env.step = record_reset, record_step
    try:
        actor.start()
        assert actor.wait_for_weights(threading.Event())
        actor.run(threading.Event())
    finally:
        actor.close()
        learner.close()
    assert len(learner.replay) == actor.stats.transitions_sent == len(seen) - 3  # 3 resets
    batch = learner.replay.sample(512)
    for drawn in zip(batch.obs, batch.obs_state, batch.next_obs, batch.next_state, strict=True):
        assert tuple(a.tobytes() for a in drawn) in pairs
    assert len({o.tobytes() for o in batch.obs}) > 10  # many different transitions sampled


def test_paced_actor_waits_for_newer_weights_then_goes_on(tmp_path):
    cfg = dataclasses.replace(load_config("smoke"), pace_actors=True)
    bus = InMemoryBus()
    actor = Actor(cfg, InMemoryTransport(bus), 0, namespace="p")
    got = collections.Counter()
    stop = threading.Event()
    flying = threading.Thread(target=actor.run, args=(stop,), daemon=True)
    tensors = named_arrays(QNetwork())
    actor.start()
    try:
        with InMemoryTransport(bus) as learner_side:
            learner_side.subscribe(routes.TRANSITIONS.pattern("p"),
                                   lambda k, p: got.update(n=len(wire.decode_transitions(p))))

            def weights(version: int, env_steps: int, allowed: int) -> None:
                learner_side.publish(routes.WEIGHTS.key("p"), wire.encode(wire.Weights(
                    version=version, tensors=tensors, env_steps=env_steps, epsilon=0.1,
                    env_steps_allowed=allowed)))

            weights(1, 0, 10)
            flying.start()
            # it stops before the 11th step, having sent all 10 for the learner to train on
            wait_for(lambda: got["n"] == 10, 30, "the actor to flush its 10 allowed steps")
            wait_for(lambda: actor.stats.paused_s > 0 or actor.stats.env_steps > 10, 30,
                     "the actor to pause")
            assert actor.stats.env_steps == 10
            weights(2, 10, 25)  # training caught up: 15 more
            wait_for(lambda: got["n"] == 25, 30, "the actor to take the next 15 steps")
            assert actor.stats.env_steps == 25 and actor.stats.weights_version == 2
    finally:
        stop.set()
        flying.join(timeout=30)
        actor.close()


def test_paced_actor_flies_on_when_the_learner_goes_silent(tmp_path):
    cfg = dataclasses.replace(load_config("smoke"), pace_actors=True, max_weights_lag_s=0.5)
    bus = InMemoryBus()
    actor = Actor(cfg, InMemoryTransport(bus), 0, namespace="q")
    actor.start()
    stop = threading.Event()
    flying = threading.Thread(target=actor.run, args=(stop,), daemon=True)
    try:
        with InMemoryTransport(bus) as learner_side:
            learner_side.publish(routes.WEIGHTS.key("q"), wire.encode(wire.Weights(
                version=1, tensors=named_arrays(QNetwork()), env_steps=0, epsilon=0.1,
                env_steps_allowed=5)))
            flying.start()
            wait_for(lambda: actor.stats.env_steps > 20, 60, "the actor to fly on unpaced")
            assert actor.stats.paused_s > 0  # it did wait first
    finally:
        stop.set()
        flying.join(timeout=30)
        actor.close()


def test_paced_cluster_holds_the_replay_ratio(tmp_path, caplog):
    # Unpaced, this cluster ends ~90 % behind its ratio (the actors outrun the updates).
    # The improved preset's pacing: a lag of 20 updates, 16 transitions a batch, 1 update
    # per 2 env steps.
    cfg = dataclasses.replace(load_config("smoke"), pace_actors=True, flights=20,
                              publish_every=10, transition_batch=16, update_every=2)
    learner, team, alive = run_cluster(tmp_path, cfg)
    assert learner.finished
    stats = learner.stats()
    due = stats["trainable_steps"] // cfg.update_every
    # Behind by at most the pacing lag (2 * publish_every updates) plus what the other actor
    # had not flushed yet when the weights were made; never ahead of the ratio.
    slack = ReplayRatio.of(cfg).usual_lag(len(team), cfg.transition_batch)
    assert slack == 2 * cfg.publish_every + len(team) * cfg.transition_batch // cfg.update_every
    assert due >= 3 * slack
    assert due - slack - 1 <= stats["updates"] <= due
    assert "updates behind" not in caplog.text  # a healthy paced run is not a warning
    assert stats["transitions_received"] == sum(a.stats.transitions_sent for a in team)
    assert any(a.stats.paused_s > 0 for a in team)


def _record_target_copies(monkeypatch) -> tuple[list[int], list[int], list[tuple[int, int]]]:
    """Records the learner's target copies: the updates made at each copy, those of them that
    were `target_every`'s (env steps), and the updates count the first pre-training burst
    began and ends at."""
    copies: list[int] = []
    synced: list[int] = []
    pretraining: list[tuple[int, int]] = []
    copy, sync, begin = Trainer.copy_target, Trainer.sync_target, Learner._pretraining

    def record_copy(self):
        copies.append(self.updates)
        copy(self)

    def record_sync(self, env_steps):
        done = sync(self, env_steps)
        if done:
            synced.append(self.updates)
        return done

    def record_begin(self, due):
        made = begin(self, due)
        if self._pretraining_until and not pretraining:
            pretraining.append((self._pretraining_from, self._pretraining_until))
        return made

    monkeypatch.setattr(Trainer, "copy_target", record_copy)
    monkeypatch.setattr(Trainer, "sync_target", record_sync)
    monkeypatch.setattr(Learner, "_pretraining", record_begin)
    return copies, synced, pretraining


def test_pretraining_updates_are_made_while_the_paced_actors_wait(tmp_path, caplog,
                                                                   monkeypatch):
    """`demo_updates`: when the cluster has counted `demo_steps` env steps, the learner makes
    that many updates more before the actors step on (beyond the pacing's usual slack), and
    holds the target through them (no `demo_target_every`)."""
    cfg = dataclasses.replace(load_config("smoke"), pace_actors=True, flights=12,
                              publish_every=10, transition_batch=16, update_every=2,
                              demo_steps=150, demo_updates=200)
    copies, synced, pretraining = _record_target_copies(monkeypatch)
    seen: list[tuple[int, int]] = []  # (the learner's env steps, its updates) at each update
    left: list[int] = []  # the stats' pre-training updates still to make, at each update
    maybe_train = Learner._maybe_train

    def record(self):
        made = maybe_train(self)
        if made:
            seen.append((self.ledger.counters.env_steps, self.trainer.updates))
            left.append(self.figures()["pretraining_left"])
        return made

    monkeypatch.setattr(Learner, "_maybe_train", record)
    caplog.set_level("INFO", logger="quadnav.learner")
    learner, team, _ = run_cluster(tmp_path, cfg)
    assert learner.finished
    stats = learner.stats()
    slack = ReplayRatio.of(cfg).usual_lag(len(team), cfg.transition_batch)
    due = stats["trainable_steps"] // cfg.update_every + cfg.demo_updates
    assert due - slack - 1 <= stats["updates"] <= due
    begun = next(i for i, n in enumerate(left) if n > 0)  # the pre-training's first update
    env_at, updates_at = seen[begun]
    assert env_at >= cfg.demo_steps and left[begun] >= cfg.demo_updates - 1
    during = [env for env, updates in seen[begun:]
              if updates <= updates_at + cfg.demo_updates - slack]
    assert len(during) >= cfg.demo_updates - slack
    assert max(during) - env_at <= slack * cfg.update_every  # the actors waited
    assert seen[-1][0] > max(during)  # and flew on after (to the run's last flight)
    assert caplog.text.count("pre-training: ") == caplog.text.count("pre-training done") == 1
    assert left[-1] == 0 and max(left) == left[begun]
    assert "updates behind" not in caplog.text
    assert len(pretraining) == 1 and pretraining[0][1] - pretraining[0][0] >= cfg.demo_updates
    assert [u for u in copies if u not in synced] == [] and synced  # env steps' copies only


def test_the_target_is_copied_every_demo_target_every_pretraining_updates(tmp_path, monkeypatch):
    """`demo_target_every`: while the actors wait for the pre-training's updates no env step
    is flown, so `target_every`'s copies stop; with it, the target is copied every that many
    of them (counted from the first), and only during them. Without it (0) the target is held
    through them: the test above."""
    every = 50
    cfg = dataclasses.replace(load_config("smoke"), pace_actors=True, flights=12,
                              publish_every=10, transition_batch=16, update_every=2,
                              demo_steps=150, demo_updates=200, demo_target_every=every)
    copies, synced, pretraining = _record_target_copies(monkeypatch)
    learner, _, _ = run_cluster(tmp_path, cfg)
    assert learner.finished and len(pretraining) == 1
    start, end = pretraining[0]
    assert end - start >= cfg.demo_updates
    assert [u for u in copies if u not in synced] == list(range(start + every, end + 1, every))
    assert synced  # target_every's copies go on around them


def test_ranks_follow_actors_joining_and_leaving(tmp_path):
    """The learner's weights list the live actors; each actor's rank and cluster size follow
    as actors come and go (no actor is told the cluster's size)."""
    cfg = dataclasses.replace(load_config("smoke"), per_actor_eps=True)
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), tmp_path, namespace="r")
    team = {i: Actor(cfg, InMemoryTransport(bus), i, namespace="r") for i in (20, 7, 12)}
    stop = threading.Event()
    training = threading.Thread(target=learner.run, args=(stop,), daemon=True)
    try:
        for actor in team.values():
            actor.start()
        learner.start()
        training.start()

        def ranks(want: dict[int, tuple[int, int]]) -> bool:
            return all((team[i].stats.rank, team[i].stats.cluster_size) == r
                       for i, r in want.items())

        wait_for(lambda: ranks({7: (0, 3), 12: (1, 3), 20: (2, 3)}), 30, "ranks of 3")
        eps = team[7].epsilon()
        assert team[20].epsilon() == pytest.approx(eps ** 8)
        assert team[12].epsilon() == pytest.approx(eps ** 4.5)
        team.pop(12).close()
        wait_for(lambda: ranks({7: (0, 2), 20: (1, 2)}), 30, "ranks of 2 after a leave")
        team[3] = Actor(cfg, InMemoryTransport(bus), 3, namespace="r")
        team[3].start()
        wait_for(lambda: ranks({3: (0, 3), 7: (1, 3), 20: (2, 3)}), 30, "ranks after a join")
    finally:
        stop.set()
        training.join(timeout=30)
        for actor in team.values():
            actor.close()
        learner.close()
