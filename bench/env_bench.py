"""Env steps/s vs its floor.

Figure: `QuadNavEnv.step` throughput with the default 256x144 camera, flying the navigator alone
on test-split layouts, resets (layout rebuild + first render) included, as an actor sees it.
Floor: at the same layouts and camera poses (the same seeds, replayed), the work no env can
skip per step: one 256x144 depth render, the metric conversion + INTER_AREA resize, and the 120
physics substeps of one 0.5 s decision.
`ratio` = env time per step / floor time per step (1.0 = no overhead; target <= 1.3).
"""

from __future__ import annotations

import time

import cv2
import pybullet as p

from common.sim.env import SUBSTEPS, QuadNavEnv
from common.spec import FORWARD, FRAME_SIZE


def run(quick: bool = False) -> dict[str, float | str]:
    steps = 300 if quick else 1500
    env = QuadNavEnv(split="test")
    try:
        env.reset(seed=0)
        env_s = _time_env(env, steps)
        floor_s = _time_floor(env, steps)
    finally:
        env.close()
    return {"value": round(1 / env_s, 1), "unit": "env steps/s",
            "reference": round(1 / floor_s, 1), "ratio": round(env_s / floor_s, 3)}


def _time_env(env: QuadNavEnv, steps: int) -> float:
    env.reset(seed=1)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(FORWARD)
        if terminated or truncated:
            env.reset()
    return (time.perf_counter() - start) / steps


def _time_floor(env: QuadNavEnv, steps: int) -> float:
    """The floor's work at exactly the poses and layouts the env flew (same seeds)."""
    env.reset(seed=1)
    elapsed = 0.0
    for _ in range(steps):
        pose = env.camera_pose()
        saved = p.saveState(physicsClientId=env.client)
        start = time.perf_counter()
        depth = env.camera.render_metric(*pose)
        cv2.resize(depth, (FRAME_SIZE, FRAME_SIZE), interpolation=cv2.INTER_AREA)
        for _ in range(SUBSTEPS):
            p.stepSimulation(physicsClientId=env.client)
        elapsed += time.perf_counter() - start
        p.restoreState(saved, physicsClientId=env.client)
        p.removeState(saved, physicsClientId=env.client)
        _, _, terminated, truncated, _ = env.step(FORWARD)  # untimed: move on like the env
        if terminated or truncated:
            env.reset()
    return elapsed / steps
