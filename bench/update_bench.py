"""Learner update cost vs a bare PyTorch update.

Figure: one learner update as the learner does it: sample 32 transitions from a full replay
(rebuilding 2 x 4-frame stacks per transition from the frame ring), to tensors, `train_step`
(TD target from the target network, loss, Adam step). Reference: the same network, loss and
optimizer on one ready-made batch of tensors, nothing else. Both single-threaded like the
learner. `ratio` = figure time / reference time (target <= 1.15).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from common.config import load_config
from common.network import QNetwork
from learner.losses import train_step
from learner.replay import ReplayBuffer


def run(quick: bool = False) -> dict[str, float | str]:
    torch.set_num_threads(1)
    cfg = load_config("paper")
    updates = 30 if quick else 150
    replay = _full_replay(cfg.replay_capacity if not quick else 5000)
    ready = replay.sample(cfg.batch_size).to_torch()
    ours = _time(lambda: train_step(*_nets(0), replay.sample(cfg.batch_size), cfg), updates)
    bare = _time(lambda: train_step(*_nets(0), ready, cfg), updates)
    return {"value": round(ours * 1e3, 2), "unit": "ms/update", "reference": round(bare * 1e3, 2),
            "ratio": round(ours / bare, 3)}


_NETS: dict[int, tuple] = {}


def _nets(key: int) -> tuple:
    if key not in _NETS:
        online, target = QNetwork(), QNetwork()
        _NETS[key] = (online, target, torch.optim.Adam(online.parameters(), lr=1e-4))
    return _NETS[key]


def _full_replay(capacity: int) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    replay = ReplayBuffer(capacity, seed=0)
    frames = rng.integers(0, 256, (64, 80, 80), dtype=np.uint8)
    for stream in range(2):
        replay.start_episode(stream, frames[0])
    for i in range(capacity):
        stream = i % 2
        end = (i // 2) % 30 == 29
        replay.add(stream, i % 13, 0.1, frames[i % 64], terminated=end, truncated=False)
        if end:
            replay.start_episode(stream, frames[(i + 1) % 64])
    return replay


def _time(update, n: int) -> float:
    """Median seconds per call, interleaving nothing else (warm-up first)."""
    for _ in range(5):
        update()
    samples = []
    for _ in range(n):
        start = time.perf_counter()
        update()
        samples.append(time.perf_counter() - start)
    return float(np.median(samples))
