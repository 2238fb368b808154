"""The learner's other parts, each without its threads: the trainer, the checkpoint state, the
weights publisher and the stats (learner/trainer.py, state.py, publisher.py, stats.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from support.waits import wait_for

from common.config import load_config
from common.protocol import checkpoint as ckpt
from common.protocol import routes, wire
from common.schedule import NO_LIMIT
from common.transport.memory import InMemoryBus, InMemoryTransport
from learner import state
from learner.ledger import Ledger
from learner.publisher import WeightsPublisher
from learner.replay import Batch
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
