"""The peer of the cluster benchmark: Stable-Baselines3's single-process `DQN`.

Same environment (`QuadNavEnv`, train split, default camera), same network (the paper's conv
trunk -> 1600 -> 512 -> 13: SB3's Q-network puts `net_arch=[512]` and the 13 outputs on top
of our features extractor), the paper's schedule (`train_freq` 50, one gradient step,
`target_update_interval` 500, batch 32, γ 0.99, ε 0.1 -> 0.001), one torch thread.
Needs the `bench` extra: `pip install -e '.[bench]'`.
"""

from __future__ import annotations

import time

import gymnasium as gym
import torch
from torch import nn

from common.network import FLAT_FEATURES, QNetwork
from common.sim.env import QuadNavEnv


class QuadNavFeatures(nn.Module):
    """Our conv trunk as an SB3 features extractor (SB3 scales uint8 images to [0, 1])."""

    def __init__(self, observation_space: gym.spaces.Box) -> None:
        super().__init__()
        self.observation_space = observation_space
        self.features_dim = FLAT_FEATURES
        self.trunk = QNetwork()
        del self.trunk.fc1, self.trunk.fc2  # SB3 adds the 512 and 13 layers

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.trunk.features(obs)


def steps_per_s(warmup: int, measured: int) -> float:
    """SB3 DQN's env steps/s over `measured` steps after `warmup` (learning under way)."""
    try:
        from stable_baselines3 import DQN
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError as e:
        raise RuntimeError("the cluster benchmark's peer needs stable-baselines3: "
                           "pip install -e '.[bench]'") from e

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.marks: dict[int, float] = {}

        def _on_step(self) -> bool:
            if self.num_timesteps in (warmup, warmup + measured):
                self.marks[self.num_timesteps] = time.perf_counter()
            return True

    torch.set_num_threads(1)
    env = QuadNavEnv(split="train")
    model = DQN("CnnPolicy", env, learning_starts=500, buffer_size=50_000, batch_size=32,
                gamma=0.99, train_freq=50, gradient_steps=1, target_update_interval=500,
                exploration_initial_eps=0.1, exploration_final_eps=0.001,
                exploration_fraction=0.5, learning_rate=1e-4, device="cpu", seed=0,
                optimize_memory_usage=False,
                policy_kwargs={"features_extractor_class": QuadNavFeatures, "net_arch": [512],
                               "normalize_images": True})
    clock = Clock()
    try:
        model.learn(total_timesteps=warmup + measured, callback=clock)
    finally:
        env.close()
    return measured / (clock.marks[warmup + measured] - clock.marks[warmup])
