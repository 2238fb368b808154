"""Bytes on the wire per transition vs a naive message.

Figure: the actor's real messages (`wire.TransitionBatch`, 16 steps a batch, each new
frame once, the reset frame once per episode) over real flights, in bytes per transition.
Reference: a naive msgpack map per transition of (obs, next_obs, action, reward, done), the
stacks as raw uint8 bytes. `ratio` = reference / figure (how many times smaller; target >= 6).
"""

from __future__ import annotations

import msgpack
import numpy as np

from common.protocol import wire
from common.sim.env import QuadNavEnv


def run(quick: bool = False) -> dict[str, float | str]:
    flights = 3 if quick else 10
    env = QuadNavEnv(split="train", camera="fast")
    rng = np.random.default_rng(0)
    ours = naive = transitions = 0
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(flights):
            first, steps, done = obs[-1], [], False
            while not done:
                action = int(rng.integers(13))
                next_obs, reward, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
                naive += len(msgpack.packb({"obs": obs.tobytes(), "next_obs": next_obs.tobytes(),
                                            "action": action, "reward": float(reward),
                                            "done": bool(terminated)}, use_bin_type=True))
                steps.append((next_obs[-1], action, reward, terminated, truncated))
                obs = next_obs
            for i in range(0, len(steps), 16):
                chunk = steps[i:i + 16]
                frames, actions, rewards, term, trunc = zip(*chunk, strict=True)
                ours += len(wire.encode(wire.TransitionBatch(
                    actor=0, seq=transitions + i, episode=0,
                    first_frame=first if i == 0 else None, frames=np.stack(frames),
                    actions=np.array(actions, np.uint8), rewards=np.array(rewards, np.float32),
                    terminated=np.array(term), truncated=np.array(trunc))))
            transitions += len(steps)
            obs, _ = env.reset()
    finally:
        env.close()
    per, naive_per = ours / transitions, naive / transitions
    return {"value": round(per, 1), "unit": "bytes/transition", "reference": round(naive_per, 1),
            "ratio": round(naive_per / per, 2)}
