"""DrQ's random shift (Kostrikov, Yarats and Fergus 2020), for the learner's batches.

Each stack of a batch is padded by `pad` pixels on every side, repeating its edge, and cut
back to its size at a random offset: one offset per stack, the same for the stack's frames,
drawn apart for obs and next_obs. A shift of a few pixels keeps what the frame shows but
not where, so the value network cannot key on exact pixel positions: the regulariser that
made DQN from pixels data-efficient in DrQ. The actors and the evaluator see unshifted frames.
"""

from __future__ import annotations

import numpy as np


def random_shift(stacks: np.ndarray, pad: int, rng: np.random.Generator) -> np.ndarray:
    """`stacks` (B, C, H, W) uint8, each shifted by up to `pad` pixels in x and y."""
    if pad <= 0:
        return stacks
    b, _, h, w = stacks.shape
    padded = np.pad(stacks, ((0, 0), (0, 0), (pad, pad), (pad, pad)), mode="edge")
    offsets = rng.integers(0, 2 * pad + 1, (b, 2))
    out = np.empty_like(stacks)
    for i, (dy, dx) in enumerate(offsets):
        out[i] = padded[i, :, dy:dy + h, dx:dx + w]
    return out
