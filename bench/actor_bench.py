"""Actor env-step cost vs its floor.

Figure: the actor's acting loop (`actors.actor.Actor.run`) per env step: env step (256x144
render, 120 physics substeps, the cascaded controller), the ε-greedy DQN forward (one torch
thread), batching and publishing the transitions (encoded and handed to an in-memory bus
whose subscriber drops them, so no network cost is counted) and the episode summaries, resets
included. Floor: one 256x144 depth render + metric conversion + resize + one DQN forward, at
the poses of navigator flights on the same split. `ratio` = figure time / floor time
(target <= 1.3).
"""

from __future__ import annotations

import threading
import time

import cv2
import torch

from actors.actor import Actor
from common.config import load_config
from common.network import QNetwork, greedy_actions, named_arrays
from common.protocol import routes, wire
from common.spec import FORWARD, FRAME_SIZE
from common.transport.memory import InMemoryBus, InMemoryTransport


def run(quick: bool = False) -> dict[str, float | str]:
    torch.set_num_threads(1)
    episodes = 8 if quick else 40
    cfg = load_config("paper")
    bus = InMemoryBus()
    sink = InMemoryTransport(bus)
    sink.subscribe(routes.everything("b"), lambda key, payload: None)
    actor = Actor(cfg, InMemoryTransport(bus), 0, namespace="b", max_episodes=episodes)
    try:
        actor.start()
        torch.manual_seed(0)  # the same random network, so the same flights, in every run
        sink.publish(routes.WEIGHTS.key("b"), wire.encode(wire.Weights(
            version=1, tensors=named_arrays(QNetwork()), env_steps=0, epsilon=0.1)))
        start = time.perf_counter()
        actor.run(threading.Event())
        per_step = (time.perf_counter() - start) / actor.stats.env_steps
        floor = _floor(actor, actor.stats.env_steps)
    finally:
        actor.close()
        sink.close()
    return {"value": round(1 / per_step, 1), "unit": "actor env steps/s",
            "reference": round(1 / floor, 1), "ratio": round(per_step / floor, 3)}


def _floor(actor: Actor, steps: int) -> float:
    from common.sim.env import QuadNavEnv

    env = QuadNavEnv(split="train")
    model = actor.model
    obs, _ = env.reset(seed=0)
    elapsed = 0.0
    try:
        for _ in range(steps):
            pose = env.camera_pose()
            begin = time.perf_counter()
            depth = env.camera.render_metric(*pose)
            cv2.resize(depth, (FRAME_SIZE, FRAME_SIZE), interpolation=cv2.INTER_AREA)
            greedy_actions(model, obs[None])
            elapsed += time.perf_counter() - begin
            obs, _, terminated, truncated, _ = env.step(FORWARD)  # untimed: next pose
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()
    return elapsed / steps

