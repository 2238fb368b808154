"""The peers of the cluster benchmark: Stable-Baselines3's `DQN`, with one env or with two
in subprocesses (`SubprocVecEnv`: the second core flies too, as in the cluster).

Same environment (`QuadNavEnv`, train split, default camera), same network (the paper's conv
trunk -> 1600 -> 512 -> 13: SB3's Q-network puts `net_arch=[512]` and the 13 outputs on top
of our features extractor), the paper's schedule per env step whatever the number of envs
(one gradient step per 50 env steps, the target copied every 500, batch 32, γ 0.99, ε 0.1 ->
0.001), one torch thread. Needs the `bench` extra: `pip install -e '.[bench]'`.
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


def _train_env() -> QuadNavEnv:
    return QuadNavEnv(split="train")


def steps_per_s(warmup: int, measured: int, envs: int = 1) -> float:
    """SB3 DQN's env steps/s over `measured` env steps after `warmup` (learning under way),
    with `envs` envs (more than one: each in its own process)."""
    try:
        from stable_baselines3 import DQN
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.vec_env import SubprocVecEnv
    except ImportError as e:
        raise RuntimeError("the cluster benchmark's peer needs stable-baselines3: "
                           "pip install -e '.[bench]'") from e

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.marks: dict[int, float] = {}

        def _on_step(self) -> bool:
            for mark in (warmup, warmup + measured):  # num_timesteps grows by `envs`
                if mark not in self.marks and self.num_timesteps >= mark:
                    self.marks[mark] = time.perf_counter()
            return True

    torch.set_num_threads(1)
    env = (_train_env() if envs == 1
           else SubprocVecEnv([_train_env] * envs, start_method="spawn"))
    # train_freq counts vector steps (envs env steps each); SB3 divides the target interval
    # by the number of envs itself.
    model = DQN("CnnPolicy", env, learning_starts=500, buffer_size=50_000, batch_size=32,
                gamma=0.99, train_freq=max(1, 50 // envs), gradient_steps=1,
                target_update_interval=500,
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
