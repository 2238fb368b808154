"""Augmentations of the learner's batches: DrQ's random shift (Kostrikov, Yarats and Fergus
2020), and the street's mirror image.

**Shift.** Each stack of a batch is padded by `pad` pixels on every side, repeating its edge,
and cut back to its size at a random offset: one offset per stack, the same for the stack's frames,
drawn apart for obs and next_obs. A shift of a few pixels keeps what the frame shows but
not where, so the value network cannot key on exact pixel positions: the regulariser that
made DQN from pixels data-efficient in DrQ.

**Mirror.** The task is the same seen in a mirror: a street mirrored left to right is a street,
its obstacles mirrored, the goal's bearing and every turn the other way; the flight state (the
goal's height, its distance, the range down) does not change. So a transition with its frames
flipped left to right (obs and next_obs alike), its action and the planner's action turned to
the other side (`common.spec.MIRRORED`) and its reward kept is a transition of the mirrored
street. Half the batch's transitions, drawn at random, are mirrored: the value network sees
every situation from both sides equally often, and cannot learn to prefer one side to pass
obstacles on where the frames show no reason for it. PyBullet's renderer puts the optical
axis on the centre of pixel column W/2, not between columns W/2 - 1 and W/2 (measured: a
layout's mirror image renders as its frame flipped and moved by one column), so the mirror of
column j is column W - j, and column 0, whose mirror lies outside the frame, repeats the edge.
That is exact for the cameras that render the frame's 80x80 directly (`fast`, `wide`; a test
flies a layout and its mirror image); the others resize and are refused (`TrainConfig`).

The actors and the evaluator see the frames as they are.
"""

from __future__ import annotations

import numpy as np

from common.spec import MIRRORED
from learner.replay import Batch

_MIRRORED = np.asarray(MIRRORED, np.int64)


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


def mirror_columns(width: int) -> np.ndarray:
    """The column of a frame `width` wide that each column's mirror image shows: w - j, and
    for column 0 the edge (see the module docstring)."""
    return np.r_[width - 1, width - 1:0:-1]


def random_mirror(batch: Batch, rng: np.random.Generator) -> Batch:
    """`batch` with half its transitions, at random, mirrored left to right: frames mirrored
    (`mirror_columns`), actions and planner's actions (where there is one) turned to the other
    side."""
    flip = rng.random(len(batch.actions)) < 0.5
    columns = mirror_columns(batch.obs.shape[-1])
    obs, next_obs = batch.obs.copy(), batch.next_obs.copy()
    obs[flip] = obs[flip][..., columns]
    next_obs[flip] = next_obs[flip][..., columns]
    actions = np.where(flip, _MIRRORED[batch.actions], batch.actions)
    experts = batch.experts
    if experts is not None:
        experts = np.where(flip & (experts >= 0), _MIRRORED[np.maximum(experts, 0)], experts)
    return batch._replace(obs=obs, next_obs=next_obs, actions=actions, experts=experts)
