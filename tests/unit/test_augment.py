"""The learner's batch augmentations: DrQ's random shift, and the street's mirror image."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from common.config import load_config
from common.spec import ACTIONS, MIRRORED
from learner.augment import random_mirror, random_shift
from learner.replay import Batch
from learner.trainer import Trainer


def test_each_stack_is_shifted_whole_by_at_most_pad_with_edges_repeated() -> None:
    rng = np.random.default_rng(0)
    # every pixel holds its row * w + col: a shifted pixel tells where it came from
    b, c, h, w = 16, 4, 12, 10
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    stacks = np.broadcast_to((rows * w + cols).astype(np.uint8), (b, c, h, w)).copy()
    out = random_shift(stacks, 2, rng)
    shifts = set()
    for i in range(b):
        src = out[i, 0].astype(int)
        r, q = src // w, src % w
        dy, dx = r[h // 2, w // 2] - h // 2, q[h // 2, w // 2] - w // 2
        assert abs(dy) <= 2 and abs(dx) <= 2
        assert np.array_equal(r, np.clip(rows + dy, 0, h - 1))  # edges repeat
        assert np.array_equal(q, np.clip(cols + dx, 0, w - 1))
        assert all(np.array_equal(out[i, k], out[i, 0]) for k in range(c))  # same per stack
        shifts.add((int(dy), int(dx)))
    assert len(shifts) > 5  # one draw per stack
    assert random_shift(stacks, 0, rng) is stacks


def trained_on(monkeypatch, batch: Batch, **option) -> list:
    """The tensors the trainer's update takes from `batch` under `improved`, without and with
    `option`."""
    seen = []

    def record(online, target, optimizer, tensors, cfg, scaler, next_q):
        seen.append(tensors)
        return {"loss": 0.0, "q_mean": 0.0, "grad_norm": 0.0}

    monkeypatch.setattr("learner.trainer.train_step", record)
    cfg = load_config("improved")
    Trainer(cfg).update(batch)
    Trainer(dataclasses.replace(cfg, **option)).update(batch)
    return seen


def test_the_trainer_shifts_obs_and_next_obs_apart_only_when_asked(monkeypatch) -> None:
    rng = np.random.default_rng(1)
    batch = Batch(obs=rng.integers(0, 256, (8, 4, 80, 80), dtype=np.uint8),
                  actions=rng.integers(0, 13, 8), rewards=np.zeros(8, np.float32),
                  next_obs=rng.integers(0, 256, (8, 4, 80, 80), dtype=np.uint8),
                  dones=np.zeros(8, np.float32), discounts=np.full(8, 0.99, np.float32))
    plain, shifted = trained_on(monkeypatch, batch, augment_shift=4)
    assert torch.equal(plain.obs, torch.from_numpy(batch.obs))
    assert not torch.equal(shifted.obs, plain.obs)
    assert not torch.equal(shifted.next_obs, plain.next_obs)
    with pytest.raises(ValueError, match="augment_shift"):
        dataclasses.replace(load_config("improved"), augment_shift=-1)


def test_mirrored_actions_turn_the_other_way_at_the_same_altitude() -> None:
    for a, m in enumerate(MIRRORED):
        assert ACTIONS[m].altitude == ACTIONS[a].altitude
        assert ACTIONS[m].turn_deg == -ACTIONS[a].turn_deg
        assert MIRRORED[m] == a


def _batch(rng: np.random.Generator, n: int = 64) -> Batch:
    return Batch(obs=rng.integers(0, 256, (n, 4, 6, 5), dtype=np.uint8),
                 actions=rng.integers(0, 13, n), rewards=rng.random(n).astype(np.float32),
                 next_obs=rng.integers(0, 256, (n, 4, 6, 5), dtype=np.uint8),
                 dones=np.zeros(n, np.float32), discounts=np.full(n, 0.99, np.float32),
                 experts=np.where(rng.random(n) < 0.5, rng.integers(0, 13, n), -1))


def test_a_mirrored_transition_has_both_stacks_flipped_and_both_actions_turned() -> None:
    batch = _batch(np.random.default_rng(2))
    out = random_mirror(batch, np.random.default_rng(3))
    flipped = np.array([not np.array_equal(out.obs[i], batch.obs[i])
                        for i in range(len(batch.actions))])
    assert 16 < flipped.sum() < 48  # about half
    columns = [4, 4, 3, 2, 1]  # width 5: column j shows column 5 - j, column 0 the edge
    for i, f in enumerate(flipped):
        mirror = (lambda x: x[..., columns]) if f else (lambda x: x)
        assert np.array_equal(out.obs[i], mirror(batch.obs[i]))
        assert np.array_equal(out.next_obs[i], mirror(batch.next_obs[i]))  # the same flip
        assert out.actions[i] == (MIRRORED[batch.actions[i]] if f else batch.actions[i])
        e = batch.experts[i]
        assert out.experts[i] == (-1 if e < 0 else MIRRORED[e] if f else e)
    assert np.array_equal(out.rewards, batch.rewards)
    assert out.obs is not batch.obs and np.array_equal(  # the replay's arrays are left alone
        batch.obs, _batch(np.random.default_rng(2)).obs)


def test_the_trainer_mirrors_only_when_asked(monkeypatch) -> None:
    batch = _batch(np.random.default_rng(4), 8)._replace(
        obs=np.random.default_rng(5).integers(0, 256, (8, 4, 80, 80), dtype=np.uint8),
        next_obs=np.random.default_rng(6).integers(0, 256, (8, 4, 80, 80), dtype=np.uint8))
    plain, mirrored = trained_on(monkeypatch, batch, augment_mirror=True)
    assert torch.equal(plain.actions, torch.from_numpy(batch.actions))
    changed = (mirrored.obs != plain.obs).flatten(1).any(1)
    assert 0 < int(changed.sum()) < 8
    assert torch.equal(mirrored.obs[changed][..., 1:], plain.obs[changed].flip(-1)[..., :-1])
    with pytest.raises(ValueError, match="augment_mirror needs a camera"):
        dataclasses.replace(load_config("improved"), augment_mirror=True, camera="default")
