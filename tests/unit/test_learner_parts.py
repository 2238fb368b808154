"""The learner's other parts, each without its threads: the trainer, the checkpoint state, the
weights publisher and the stats (learner/trainer.py, state.py, publisher.py, stats.py)."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest
import torch
from support.episodes import an_episode
from support.waits import wait_for

from common.config import load_config
from common.protocol import checkpoint as ckpt
from common.protocol import routes, wire
from common.schedule import NO_LIMIT
from common.transport.memory import InMemoryBus, InMemoryTransport
from learner import state
from learner.ledger import Ledger
from learner.publisher import WeightsPublisher
from learner.replay import Batch, ReplayBuffer
from learner.stats import LearnerStats
from learner.trainer import Trainer


def a_batch(size: int = 8) -> Batch:
    rng = np.random.default_rng(0)
    return Batch(obs=rng.integers(0, 256, (size, 4, 80, 80), dtype=np.uint8),
                 actions=rng.integers(0, 13, size), rewards=np.ones(size, np.float32),
                 next_obs=rng.integers(0, 256, (size, 4, 80, 80), dtype=np.uint8),
                 dones=np.zeros(size, np.float32), discounts=np.full(size, 0.99, np.float32))


@pytest.fixture
def cfg():
    return load_config("smoke")


def test_the_trainer_updates_counts_and_copies_the_target_once_per_period(cfg):
    trainer = Trainer(cfg, seed=0)
    before = trainer.weights()
    out = trainer.update(a_batch())
    assert trainer.updates == 1 and np.isfinite(out["loss"]) and trainer.loss == out["loss"]
    after = trainer.weights()
    assert not np.array_equal(before["fc2.bias"], after["fc2.bias"])
    target = {k: v.clone() for k, v in trainer.target.state_dict().items()}
    assert trainer.sync_target(cfg.target_every - 1) is False
    assert torch.equal(trainer.target.state_dict()["fc2.bias"], target["fc2.bias"])
    assert trainer.sync_target(cfg.target_every) is True
    assert trainer.sync_target(cfg.target_every + 1) is False  # once per period
    assert np.array_equal(trainer.target.state_dict()["fc2.bias"].numpy(), after["fc2.bias"])


def test_init_seed_draws_the_first_weights_apart_from_the_run_seed(cfg):
    """`init_seed` sets the networks' first weights alone: a run of seed 2 with `init_seed` 0
    starts from seed 0's weights, and its augmentation draws stay seed 2's."""
    def first(c, seed):
        t = Trainer(c, seed=seed)
        return t, t.weights()
    (t0, w0), (t2, w2) = first(cfg, 0), first(cfg, 2)
    t20, w20 = first(dataclasses.replace(cfg, init_seed=0), 2)
    assert all(np.array_equal(w20[k], w0[k]) for k in w0)
    assert not np.array_equal(w20["fc1.weight"], w2["fc1.weight"])
    assert t20._rng.integers(2**31) == t2._rng.integers(2**31) != t0._rng.integers(2**31)
    with pytest.raises(ValueError, match="init_seed"):
        dataclasses.replace(cfg, init_seed=-2)


def test_orthogonal_weight_init_draws_orthogonal_layers_zero_biases_and_a_small_head(cfg):
    """`weight_init = "orthogonal"`: each hidden layer's weights, as a (fan-out, fan-in)
    matrix, are orthogonal with ReLU's gain √2, the output layer's with gain 0.01, every bias
    is 0, and the target starts as the value network; "torch" keeps PyTorch's draws."""
    from common.network import HEAD_GAIN, QNetwork

    trainer = Trainer(dataclasses.replace(cfg, weight_init="orthogonal"), seed=0)
    for name, gain in [("conv1", 2**0.5), ("conv2", 2**0.5), ("conv3", 2**0.5),
                       ("fc1", 2**0.5), ("fc2", HEAD_GAIN)]:
        layer = getattr(trainer.online, name)
        w = layer.weight.detach().reshape(layer.weight.shape[0], -1).double()
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        assert torch.allclose(gram, gain**2 * torch.eye(len(gram), dtype=torch.double),
                              atol=1e-5), name
        assert not layer.bias.any(), name
    assert all(torch.equal(v, trainer.target.state_dict()[k])
               for k, v in trainer.online.state_dict().items())
    torch.manual_seed(0)
    plain = QNetwork().state_dict()
    default = Trainer(cfg, seed=0).online.state_dict()
    assert all(torch.equal(v, default[k]) for k, v in plain.items())
    with pytest.raises(ValueError, match="weight_init"):
        dataclasses.replace(cfg, weight_init="xavier")


def test_a_config_with_the_layer_norm_trains_and_flies_networks_with_it(cfg):
    from actors.actor import Actor

    with_norm = dataclasses.replace(cfg, layer_norm=True)
    trainer = Trainer(with_norm, seed=0)
    assert trainer.online.layer_norm and trainer.target.layer_norm
    before = trainer.weights()
    trainer.update(a_batch())
    assert not np.array_equal(before["norm.weight"], trainer.weights()["norm.weight"])
    actor = Actor(with_norm, InMemoryTransport(InMemoryBus()), 0)
    try:
        assert actor.model.layer_norm and actor._standby.layer_norm
    finally:
        actor.close()


def test_a_polyak_target_moves_tau_of_the_way_after_every_update_and_is_never_copied(cfg):
    trainer = Trainer(dataclasses.replace(cfg, target_tau=0.25), seed=0)
    before = {k: v.clone() for k, v in trainer.target.state_dict().items()}
    trainer.update(a_batch())
    online, target = trainer.online.state_dict(), trainer.target.state_dict()
    for k, old in before.items():
        torch.testing.assert_close(target[k], old + 0.25 * (online[k] - old))
    assert not torch.equal(target["fc2.bias"], online["fc2.bias"])
    assert trainer.sync_target(10 * cfg.target_every) is False
    assert torch.equal(trainer.target.state_dict()["fc2.bias"], target["fc2.bias"])
    with pytest.raises(ValueError, match="target_tau"):
        dataclasses.replace(cfg, target_tau=1.5)


def test_a_policy_ema_moves_after_every_update_and_is_what_a_checkpoint_flies(cfg, tmp_path):
    averaged = dataclasses.replace(cfg, policy_ema=0.25)
    trainer, ledger = Trainer(averaged, seed=0), Ledger(averaged.checkpoint_every)
    start = {k: v.clone() for k, v in trainer.ema.state_dict().items()}
    assert all(torch.equal(v, trainer.online.state_dict()[k]) for k, v in start.items())
    trainer.update(a_batch())
    online, ema = trainer.online.state_dict(), trainer.ema.state_dict()
    for k, old in start.items():
        torch.testing.assert_close(ema[k], old + 0.25 * (online[k] - old))
    assert not torch.equal(ema["fc2.bias"], online["fc2.bias"])
    # the actors get the value network; a checkpoint, its policy file and the evaluator the
    # average
    assert np.array_equal(trainer.weights()["fc2.bias"], online["fc2.bias"].numpy())
    saved = state.save(tmp_path, 1, trainer, ledger, weights_version=2, cfg=averaged)
    exported = ckpt.export_policy(saved.path, tmp_path / "policy.pt")
    for path in (saved.path, exported):
        assert np.array_equal(ckpt.load_policy(path).weights["fc2.bias"], ema["fc2.bias"].numpy())
    # exported with --online, the same checkpoint flies its value network
    value_net = ckpt.export_policy(saved.path, tmp_path / "online.pt", online=True)
    assert "ema" not in ckpt.load_checkpoint(value_net)
    assert np.array_equal(ckpt.load_policy(value_net).weights["fc2.bias"],
                          online["fc2.bias"].numpy())
    # a resume restores it; resumed into from a run without one, it starts at the value net
    again = Trainer(averaged, seed=1)
    state.restore(tmp_path, again, Ledger(averaged.checkpoint_every))
    assert torch.equal(again.ema.state_dict()["fc2.bias"], ema["fc2.bias"])
    plain = state.save(tmp_path / "plain", 1, Trainer(cfg, seed=0), ledger, 2, cfg)
    assert "ema" not in ckpt.load_checkpoint(plain.path)
    state.restore(tmp_path / "plain", again, Ledger(averaged.checkpoint_every))
    assert torch.equal(again.ema.state_dict()["fc2.bias"], again.online.state_dict()["fc2.bias"])
    with pytest.raises(ValueError, match="policy_ema"):
        dataclasses.replace(cfg, policy_ema=-0.1)


def test_a_reset_shrinks_the_convolutions_draws_the_rest_anew_and_keeps_the_count(cfg, tmp_path):
    """BBF's reset: each convolution's tensors go halfway to a fresh draw, the fully connected
    layers take the fresh draw, the target takes the value network's weights, Adam starts
    over; the count goes into the checkpoint and comes back on a resume."""
    from common.network import QNetwork, shrink_perturb

    net, fresh = QNetwork(), QNetwork()
    old = {k: v.clone() for k, v in net.state_dict().items()}
    shrink_perturb(net, fresh)
    now, drawn = net.state_dict(), fresh.state_dict()
    for name in ("conv1.weight", "conv2.bias", "conv3.weight"):
        torch.testing.assert_close(now[name], 0.5 * old[name] + 0.5 * drawn[name])
    for name in ("fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"):
        assert torch.equal(now[name], drawn[name])

    resetting = dataclasses.replace(cfg, reset_every=10, policy_ema=0.25)
    trainer = Trainer(resetting, seed=0)
    trainer.update(a_batch())
    trained = {k: v.clone() for k, v in trainer.online.state_dict().items()}
    assert trainer.optimizer.state
    trainer.reset()
    assert trainer.resets == 1 and not trainer.optimizer.state
    online = trainer.online.state_dict()
    assert not torch.equal(online["fc2.bias"], trained["fc2.bias"])
    assert not torch.equal(online["conv1.weight"], trained["conv1.weight"])
    for other in (trainer.target, trainer.ema):
        assert all(torch.equal(v, online[k]) for k, v in other.state_dict().items())
    # the same run draws the same reset; another seed another one
    again = Trainer(resetting, seed=0)
    again.update(a_batch())
    again.reset()
    assert torch.equal(again.online.state_dict()["fc2.bias"], online["fc2.bias"])
    other_seed = Trainer(resetting, seed=1)
    other_seed.reset()
    assert not torch.equal(other_seed.online.state_dict()["fc2.bias"], online["fc2.bias"])
    assert np.isfinite(trainer.update(a_batch())["loss"])  # Adam starts over
    state.save(tmp_path, 10, trainer, Ledger(cfg.checkpoint_every), 2, resetting)
    resumed = Trainer(resetting, seed=0)
    state.restore(tmp_path, resumed, Ledger(cfg.checkpoint_every))
    assert resumed.resets == 1
    with pytest.raises(ValueError, match="reset_every"):
        dataclasses.replace(cfg, reset_every=-1)


def test_a_checkpoint_trained_with_a_navigator_climb_flies_with_it(cfg, tmp_path):
    from evaluator.evaluate import EvalOptions
    from evaluator.policy import from_checkpoint

    climbing = dataclasses.replace(cfg, navigator_climb=0.5)
    trainer, ledger = Trainer(climbing, seed=0), Ledger(climbing.checkpoint_every)
    saved = state.save(tmp_path, 1, trainer, ledger, weights_version=2, cfg=climbing)
    assert ckpt.load_policy(saved.path).card()["navigator_climb_m_s"] == 0.5
    policy = from_checkpoint(saved.path)
    assert policy.env.navigator_climb == 0.5
    assert EvalOptions().settings_for(policy).env.navigator_climb == 0.5
    paper = state.save(tmp_path / "paper", 1, trainer, ledger, weights_version=2, cfg=cfg)
    assert EvalOptions().settings_for(from_checkpoint(paper.path)).env.navigator_climb == 0.0
    with pytest.raises(ValueError, match="navigator_climb"):
        dataclasses.replace(cfg, navigator_climb=-0.1)


def test_a_checkpoint_trained_with_wider_turns_flies_with_them(cfg, tmp_path):
    from evaluator.evaluate import EvalOptions
    from evaluator.metrics import PROTOCOL_KEYS
    from evaluator.policy import from_checkpoint

    wide = dataclasses.replace(cfg, turn_deg=30.0)
    trainer, ledger = Trainer(wide, seed=0), Ledger(wide.checkpoint_every)
    saved = state.save(tmp_path, 1, trainer, ledger, weights_version=2, cfg=wide)
    card = ckpt.load_policy(saved.path).card()
    assert card["turn_deg"] == 30.0
    assert [a["turn_deg"] for a in card["actions"][4:8]] == [30.0, 10.0, -10.0, -30.0]
    settings = EvalOptions().settings_for(from_checkpoint(saved.path))
    assert settings.env.turn_deg == 30.0 and "turn_deg" in PROTOCOL_KEYS
    paper = state.save(tmp_path / "paper", 1, trainer, ledger, weights_version=2, cfg=cfg)
    assert EvalOptions().settings_for(from_checkpoint(paper.path)).env.turn_deg == 15.0
    with pytest.raises(ValueError, match="turn"):  # they fly different actions
        ckpt.combine([ckpt.load_policy(paper.path), ckpt.load_policy(saved.path)])
    with pytest.raises(ValueError, match="turn_deg"):
        dataclasses.replace(cfg, turn_deg=90.0)


def test_a_dueling_trainers_checkpoint_flies_as_a_dueling_network(cfg, tmp_path):
    dueling = dataclasses.replace(cfg, dueling=True)
    trainer, ledger = Trainer(dueling, seed=0), Ledger(dueling.checkpoint_every)
    trainer.update(a_batch())
    assert "value.weight" in trainer.weights()
    saved = state.save(tmp_path, 1, trainer, ledger, weights_version=2, cfg=dueling)
    policy = ckpt.load_policy(saved.path)
    network = policy.network()
    assert network.dueling
    obs = a_batch().obs
    with torch.no_grad():
        assert torch.equal(network(torch.from_numpy(obs)),
                           trainer.online.eval()(torch.from_numpy(obs)))


def test_several_networks_train_apart_on_the_same_batches_and_fly_as_one(cfg, tmp_path):
    """`networks`: each network starts from its own draw (the first is a single network's) and
    learns from the batch as a run of its own would; a checkpoint flies them as one, their
    mean Q-value, and so does a policy file of two such checkpoints, each network once."""
    from common.ensemble import QEnsemble, split_members

    three = dataclasses.replace(cfg, networks=3)
    trainer, single = Trainer(three, seed=0), Trainer(cfg, seed=0)
    first = split_members(trainer.weights())
    assert len(first) == 3 and all(n.startswith("members.") for n in trainer.weights())
    assert all(np.array_equal(first[0][k], a) for k, a in single.weights().items())
    assert not np.array_equal(first[1]["fc2.weight"], first[0]["fc2.weight"])
    out, alone = trainer.update(a_batch()), single.update(a_batch())
    after = split_members(trainer.weights())
    for k, a in single.weights().items():  # the first network learnt what it would alone
        np.testing.assert_allclose(after[0][k], a, rtol=0, atol=1e-6)
    assert all(not np.array_equal(after[i]["fc2.bias"], first[i]["fc2.bias"]) for i in range(3))
    assert out["loss"] != alone["loss"] and np.isfinite(out["loss"])

    ledger = Ledger(three.checkpoint_every)
    saved = state.save(tmp_path, 1, trainer, ledger, weights_version=2, cfg=three)
    policy = ckpt.load_policy(saved.path)
    assert policy.networks == 3 and isinstance(policy.network(), QEnsemble)
    obs = torch.from_numpy(a_batch().obs)
    with torch.no_grad():
        torch.testing.assert_close(policy.network()(obs), trainer.online.eval()(obs))
    assert ckpt.load_policy(ckpt.export_policy(saved.path, tmp_path / "p.pt")).networks == 3
    trainer.update(a_batch())
    later = state.save(tmp_path, 2, trainer, ledger, weights_version=3, cfg=three)
    both = ckpt.load_policy(ckpt.export_ensemble([saved.path, later.path], tmp_path / "e.pt"))
    assert both.networks == 6
    flown = {a.tobytes() for w in (*both.ensemble_with, both.weights) for a in (w["fc2.bias"],)}
    assert len(flown) == 6  # each network once
    with pytest.raises(ValueError, match="networks must be at most 4"):
        dataclasses.replace(cfg, networks=5)
    with pytest.raises(ValueError, match="networks must be >= 1"):
        dataclasses.replace(cfg, networks=0)


def test_with_bootstrap_masks_each_network_learns_from_its_own_share_alone(cfg):
    """A network whose share holds none of a batch's transitions is not moved by it; the
    others are, and a uniform batch still reports no priorities."""
    from common.ensemble import split_members
    from learner.losses import bootstrap_masks

    two = dataclasses.replace(cfg, networks=2, bootstrap=0.5)
    trainer = Trainer(two, seed=3)
    stamps = np.arange(4000)
    masks = bootstrap_masks(stamps, 2, 0.5, seed=3)
    only_second = stamps[~masks[0] & masks[1]][:8]
    assert only_second.size == 8
    before = split_members(trainer.weights())
    out = trainer.update(a_batch()._replace(stamps=only_second))
    after = split_members(trainer.weights())
    assert all(np.array_equal(after[0][k], a) for k, a in before[0].items())
    assert not np.array_equal(after[1]["fc2.bias"], before[1]["fc2.bias"])
    assert np.isfinite(out["loss"]) and "td_errors" not in out
    with pytest.raises(ValueError, match="bootstrap must be in"):
        dataclasses.replace(cfg, bootstrap=0.0)


def test_several_networks_weights_fit_one_weights_message(cfg):
    """The actors get every network in one weights message, within the wire's limit."""
    from common.config import MAX_NETWORKS

    trainer = Trainer(dataclasses.replace(cfg, networks=MAX_NETWORKS, flight_state=True,
                                          dueling=True, layer_norm=True))
    message = wire.Weights(version=1, tensors=trainer.weights(), env_steps=0, epsilon=0.1)
    assert len(wire.encode(message)) <= wire.MAX_BYTES["weights"]


def test_the_trainer_state_is_a_copy(cfg):
    trainer = Trainer(cfg, seed=0)
    trainer.update(a_batch())
    saved = trainer.state_dict()
    trainer.update(a_batch())  # training goes on after the copy was taken
    other = Trainer(cfg, seed=1)
    other.load_state_dict(saved)
    assert other.updates == 1
    assert not torch.equal(other.online.state_dict()["fc1.bias"],
                           trainer.online.state_dict()["fc1.bias"])


def test_a_checkpoint_restores_trainer_ledger_and_weights_version(cfg, tmp_path):
    trainer, ledger = Trainer(cfg, seed=0), Ledger(cfg.checkpoint_every)
    trainer.update(a_batch())
    ledger.counters.env_steps, ledger.counters.flights = 123, 4
    saved = state.save(tmp_path, 4, trainer, ledger, weights_version=17, cfg=cfg)
    assert saved.path == ckpt.checkpoint_path(tmp_path, 4) and saved.env_steps == 123
    raw = ckpt.load_checkpoint(saved.path)
    assert raw["counters"]["updates"] == 1 and raw["counters"]["weights_version"] == 17
    assert raw["config"] == cfg.to_dict()
    trainer2, ledger2 = Trainer(cfg, seed=5), Ledger(cfg.checkpoint_every)
    path, version = state.restore(tmp_path, trainer2, ledger2)
    assert (path, version, trainer2.updates, ledger2.counters.env_steps) == (
        saved.path, 17, 1, 123)
    assert all(np.array_equal(a, b) for a, b in zip(trainer.weights().values(),
                                                    trainer2.weights().values(), strict=True))
    assert state.restore(tmp_path / "empty", trainer2, ledger2) is None


def test_keep_checkpoints_deletes_all_but_the_latest(cfg, tmp_path):
    trainer, ledger = Trainer(cfg, seed=0), Ledger(cfg.checkpoint_every)
    for flights in (3, 6, 9):
        state.save(tmp_path, flights, trainer, ledger, flights, cfg)
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == [
        "flights-000003.pt", "flights-000006.pt", "flights-000009.pt"]  # 0: keep every one
    two = dataclasses.replace(cfg, keep_checkpoints=2)
    for flights in (12, 9):  # the last save may reuse a kept name (the learner's close)
        state.save(tmp_path, flights, trainer, ledger, flights, two)
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == [
        "flights-000009.pt", "flights-000012.pt"]
    path, version = state.restore(tmp_path, Trainer(two), Ledger(two.checkpoint_every))
    assert (path.name, version) == ("flights-000012.pt", 12)
    with pytest.raises(ValueError, match="keep_checkpoints"):
        dataclasses.replace(cfg, keep_checkpoints=-1)


def filled_replay(cfg, n: int, seed: int = 0) -> ReplayBuffer:
    replay = ReplayBuffer(cfg.replay_capacity, n_step=cfg.n_step, gamma=cfg.gamma, seed=seed)
    rng = np.random.default_rng(seed)
    replay.start_episode(0, rng.integers(0, 256, (80, 80), dtype=np.uint8))
    for i in range(n):
        replay.add(0, i % 13, float(i), rng.integers(0, 256, (80, 80), dtype=np.uint8),
                   terminated=False, truncated=i == n - 1)
    return replay


def test_a_checkpoint_with_its_replay_restores_the_replay(cfg, tmp_path):
    trainer, ledger = Trainer(cfg, seed=0), Ledger(cfg.checkpoint_every)
    replay = filled_replay(cfg, 300)
    state.save(tmp_path, 3, trainer, ledger, 1, cfg, replay)
    saved = state.save(tmp_path, 6, trainer, ledger, 2, cfg, replay)
    assert saved.replay_size == 300
    assert sorted(p.name for p in (tmp_path / "replay").iterdir()) == ["flights-000006.pt"]
    again = ReplayBuffer(cfg.replay_capacity, n_step=cfg.n_step, gamma=cfg.gamma, seed=0)
    state.restore(tmp_path, Trainer(cfg), Ledger(cfg.checkpoint_every), again)
    assert len(again) == 300
    a, b = replay.sample(16), again.sample(16)  # the same rng state: the same batch
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_a_replay_that_does_not_belong_is_not_used(cfg, tmp_path, caplog):
    trainer, ledger = Trainer(cfg, seed=0), Ledger(cfg.checkpoint_every)
    state.save(tmp_path, 3, trainer, ledger, 1, cfg, filled_replay(cfg, 100))
    state.save(tmp_path, 6, trainer, ledger, 2, cfg, filled_replay(cfg, 50, seed=1))
    # A learner killed between the two files of a save: the replay is another save's.
    ckpt.save_replay(ckpt.replay_path(tmp_path, 6), filled_replay(cfg, 70).state_dict(), "x")
    again = ReplayBuffer(cfg.replay_capacity, n_step=cfg.n_step, gamma=cfg.gamma)
    state.restore(tmp_path, Trainer(cfg), Ledger(cfg.checkpoint_every), again)
    assert len(again) == 0 and "another save" in caplog.text
    state.save(tmp_path, 9, trainer, ledger, 3, cfg)  # without its replay
    state.restore(tmp_path, Trainer(cfg), Ledger(cfg.checkpoint_every), again)
    assert len(again) == 0 and "saved without its replay" in caplog.text


def test_resuming_from_a_policy_file_is_refused(cfg, tmp_path, smoke_run_dir):
    policy = ckpt.export_policy(smoke_run_dir / "checkpoints" / "flights-000003.pt",
                                ckpt.checkpoint_path(tmp_path, 3))
    with pytest.raises(ckpt.CheckpointError, match=policy.name):
        state.restore(tmp_path, Trainer(cfg), Ledger(cfg.checkpoint_every))


def test_the_publisher_numbers_versions_and_serves_the_newest(cfg):
    bus = InMemoryBus()
    got: list[wire.Weights] = []
    with InMemoryTransport(bus) as learner_side, InMemoryTransport(bus) as actor_side:
        routes.WEIGHTS.subscribe(actor_side, "p", got.append, pytest.fail)
        publisher = WeightsPublisher(learner_side, "p", version=41)  # resumed at 41
        try:
            assert publisher.latest() is None
            tensors = Trainer(cfg).weights()
            assert publisher.publish(tensors, env_steps=5, epsilon=0.2,
                                     env_steps_allowed=NO_LIMIT) == 42
            wait_for(lambda: got, 10, "the published weights")
            assert (got[0].version, got[0].env_steps, got[0].epsilon) == (42, 5, 0.2)
            assert wire.decode_weights(publisher.latest()).version == 42
            assert not publisher.should_release(NO_LIMIT)  # nothing more to allow
        finally:
            publisher.close()


def test_the_publisher_tells_how_far_behind_a_version_is(cfg, monkeypatch):
    clock = [100.0]
    monkeypatch.setattr("learner.publisher.time.monotonic", lambda: clock[0])
    with InMemoryTransport(InMemoryBus()) as transport:
        publisher = WeightsPublisher(transport, "p")
        try:
            tensors = Trainer(cfg).weights()
            for _ in range(3):  # versions 1, 2, 3 made at 100, 101, 102
                publisher.publish(tensors, env_steps=0, epsilon=0.1,
                                  env_steps_allowed=NO_LIMIT, actors=(3, 9))
                clock[0] += 1.0
            assert publisher.lag(3) == (0, 0.0)
            assert publisher.lag(1) == (2, pytest.approx(2.0))  # v2 came 2 s ago
            assert publisher.lag(-1) == (3, pytest.approx(3.0))  # none yet: since v1
            assert wire.decode_weights(publisher.latest()).actors == (3, 9)
        finally:
            publisher.close()


def test_stats_compose_the_parts_and_write_atomically(tmp_path):
    stats = LearnerStats(tmp_path)
    try:
        books = Ledger(checkpoint_every=10).snapshot()
        out = stats.compose(books, updates=3, weights_version=2, replay_size=9,
                            loss=float("nan"), finished=False)
        assert out["updates"] == 3 and out["loss"] is None and out["env_steps_per_s"] == 0.0
        assert out["episode_return_mean"] is None
        stats.write(out)
        assert json.loads((tmp_path / "learner_stats.json").read_text())["weights_version"] == 2
    finally:
        stats.close()


def test_stats_give_the_recent_training_flights_outcomes(tmp_path):
    """Over the last RECENT_FLIGHTS flights only: the oldest ones leave the rates."""
    from learner.stats import RECENT_FLIGHTS

    def flight(i, collided, reached):
        return an_episode(i, collided=collided, reached_goal=reached, episode_return=float(i))

    stats = LearnerStats(tmp_path)
    try:
        books = Ledger(checkpoint_every=10).snapshot()
        assert stats.compose(books, updates=0)["recent_collision_rate"] is None
        for i in range(RECENT_FLIGHTS):  # these all collide, then leave the window
            stats.on_episode(flight(i, True, False), env_steps=20 * i)
        assert stats.compose(books, updates=0)["recent_collision_rate"] == 1.0
        for i in range(RECENT_FLIGHTS, 2 * RECENT_FLIGHTS):  # 1 in 4 collide, the rest arrive
            stats.on_episode(flight(i, i % 4 == 0, i % 4 != 0), env_steps=20 * i)
        out = stats.compose(books, updates=0)
        assert out["recent_collision_rate"] == 0.25 and out["recent_success_rate"] == 0.75
        assert out["episode_return_mean"] == pytest.approx(1.5 * RECENT_FLIGHTS - 0.5)
        assert out["recent_planner_collision_rate"] is None
        for i in range(10):  # the planner's flights are its own figure, not the network's
            stats.on_episode(an_episode(i, collided=i < 3, episode_return=-100.0,
                                        demonstration=True), env_steps=20 * i)
        out = stats.compose(books, updates=0)
        assert out["recent_collision_rate"] == 0.25 and out["recent_success_rate"] == 0.75
        assert out["episode_return_mean"] == pytest.approx(1.5 * RECENT_FLIGHTS - 0.5)
        assert out["recent_planner_collision_rate"] == pytest.approx(0.3)
    finally:
        stats.close()


def test_quadnav_ups_bar_shows_training_collisions_and_the_latest_test_ones():
    from types import SimpleNamespace

    from deploy.cluster import _progress

    stats = {"env_steps_per_s": 181.4, "updates": 90, "recent_collision_rate": None}
    alone = SimpleNamespace(follow=False)
    assert _progress(stats, alone) == "181 env steps/s, 90 updates"
    stats["recent_collision_rate"] = 0.25
    assert _progress(stats, alone) == "181 env steps/s, 90 updates, training collisions 25%"
    followed = SimpleNamespace(follow=True, evaluations=list)
    assert _progress(stats, followed).endswith("training collisions 25%, test collisions -")
    stats["recent_planner_collision_rate"] = 0.04
    assert _progress(stats, alone).endswith("training collisions 25% (planner 4%)")
    tested = [SimpleNamespace(collision_rate=0.5), SimpleNamespace(collision_rate=0.08)]
    followed.evaluations = lambda: tested
    assert _progress(stats, followed).endswith(", test collisions 8%")
    stats["pretraining_left"] = 1200
    assert _progress(stats, alone).startswith(
        "181 env steps/s, 90 updates (pre-training: 1200 more while the actors wait), training")


def test_learner_health_fails_only_when_due_updates_stall_while_actors_send(cfg, tmp_path):
    from learner.service import Learner

    with InMemoryTransport(InMemoryBus()) as transport:
        learner = Learner(cfg, transport, tmp_path)
        try:
            learner.health_timeout = 5.0
            assert learner.health() is None  # nothing due
            learner.replay = filled_replay(cfg, cfg.learning_starts + 10)
            learner.ledger.counters.trainable_steps = 10 * cfg.update_every  # 10 updates due
            now = time.monotonic()
            learner._updated_at, learner._received_at = now - 60, now
            assert "no update for 60 s while actors send (10 due)" in learner.health()
            learner._received_at = now - 60  # the actors went quiet: not a stall
            assert learner.health() is None
            names = {m.name for m in learner.metrics()}
            assert {"quadnav_env_steps", "quadnav_replay_ratio", "quadnav_messages_rejected",
                    "quadnav_actor_policy_lag_seconds"} <= names
            assert "quadnav_recent_collision_rate" not in names  # no training flight yet
        finally:
            learner.weights.close()
            learner._dir_lock.close()
