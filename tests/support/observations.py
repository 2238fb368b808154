"""Observations as a policy meets them in flight, to compare networks on."""

from __future__ import annotations

import numpy as np
import torch

from common.sim.env import QuadNavEnv
from evaluator.policy import NetworkPilot


def recorded_observations(model: torch.nn.Module, camera: str, n: int) -> np.ndarray:
    """`n` observations of training flights flown by `model` (greedy, then some random)."""
    env = QuadNavEnv(split="train", camera=camera)
    pilot, rng = NetworkPilot(model), np.random.default_rng(0)
    seen = []
    try:
        obs, info = env.reset(seed=0)
        while len(seen) < n:
            seen.append(obs)
            greedy = rng.random() < 0.7
            action = (pilot.act(obs, 0.0, info["flight_state"], False) if greedy
                      else rng.integers(13))
            obs, _, terminated, truncated, info = env.step(int(action))
            if terminated or truncated:
                obs, info = env.reset()
    finally:
        env.close()
    return np.stack(seen)
