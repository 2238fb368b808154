"""DrQ's random shift of the learner's batches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from common.config import load_config
from learner.augment import random_shift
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


def test_the_trainer_shifts_obs_and_next_obs_apart_only_when_asked(monkeypatch) -> None:
    rng = np.random.default_rng(1)
    batch = Batch(obs=rng.integers(0, 256, (8, 4, 80, 80), dtype=np.uint8),
                  actions=rng.integers(0, 13, 8), rewards=np.zeros(8, np.float32),
                  next_obs=rng.integers(0, 256, (8, 4, 80, 80), dtype=np.uint8),
                  dones=np.zeros(8, np.float32), discounts=np.full(8, 0.99, np.float32))
    seen = []

    def record(online, target, optimizer, tensors, cfg, scaler, next_q):
        seen.append(tensors)
        return {"loss": 0.0, "q_mean": 0.0, "grad_norm": 0.0}

    monkeypatch.setattr("learner.trainer.train_step", record)
    cfg = load_config("improved")
    Trainer(cfg).update(batch)
    Trainer(dataclasses.replace(cfg, augment_shift=4)).update(batch)
    plain, shifted = seen
    assert torch.equal(plain.obs, torch.from_numpy(batch.obs))
    assert not torch.equal(shifted.obs, plain.obs)
    assert not torch.equal(shifted.next_obs, plain.next_obs)
    with pytest.raises(ValueError, match="augment_shift"):
        dataclasses.replace(cfg, augment_shift=-1)
