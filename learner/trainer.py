"""The value and target networks and their optimizer: one update, the target copy, their state.

The maths of an update is `learner.losses.train_step` (pure functions of tensors); this class
owns what it updates and counts what it did. Its lock guards the networks and the optimizer,
so a checkpoint taken from another thread sees them between two updates, never during one.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
import torch

from common.config import TrainConfig
from common.network import QNetwork, named_arrays
from learner.losses import train_step
from learner.replay import Batch


class Trainer:
    """Online and target `QNetwork`s and Adam (paper §III-F)."""

    def __init__(self, cfg: TrainConfig, seed: int = 0) -> None:
        self.cfg = cfg
        torch.manual_seed(seed)
        self.online, self.target = QNetwork(), QNetwork()
        self.target.load_state_dict(self.online.state_dict())
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr)
        self.updates = 0
        self.target_syncs = 0
        self.loss = math.nan
        self.q_mean = math.nan
        self.lock = threading.Lock()

    def update(self, batch: Batch) -> dict[str, float]:
        """One mini-batch update; returns `train_step`'s loss, q_mean and grad_norm."""
        with self.lock:
            out = train_step(self.online, self.target, self.optimizer, batch, self.cfg)
            self.updates += 1
        self.loss, self.q_mean = out["loss"], out["q_mean"]
        return out

    def sync_target(self, env_steps: int) -> bool:
        """Copy the value network into the target once per `target_every` env steps of the
        cluster (paper §III-F); True when it copied."""
        syncs = env_steps // self.cfg.target_every
        if syncs <= self.target_syncs:
            return False
        with self.lock:
            self.target.load_state_dict(self.online.state_dict())
            self.target_syncs = syncs
        return True

    def weights(self) -> dict[str, np.ndarray]:
        """The value network's tensors as the wire carries them (float32, OIHW convs)."""
        with self.lock:
            return named_arrays(self.online)

    # --- Saveable

    def state_dict(self) -> dict[str, Any]:
        """Copies of everything an update changes (taken between two updates)."""
        with self.lock:
            return {"online": _copy(self.online.state_dict()),
                    "target": _copy(self.target.state_dict()),
                    "optimizer": _copy(self.optimizer.state_dict()),
                    "updates": self.updates, "target_syncs": self.target_syncs}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Raises `RuntimeError`, `ValueError` or `KeyError` when `state` does not fit."""
        with self.lock:
            self.online.load_state_dict(state["online"])
            self.target.load_state_dict(state["target"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.updates = int(state.get("updates", 0))
            self.target_syncs = int(state.get("target_syncs", 0))


def _copy(x: Any) -> Any:
    """A deep copy of tensors in nested dicts and lists (state dicts share their storage)."""
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, dict):
        return {k: _copy(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_copy(v) for v in x]
    return x
