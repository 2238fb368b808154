"""The DQN maths as pure functions of tensors, unit-tested on hand-made batches.

Paper §III-F, eq. (5): loss = (y - Q(s, a))^2 with y = R + gamma * max_a' Q_target(s', a'),
or y = R at a terminal state. Options of the `improved` preset (docs/design.md §2.2): Double
DQN targets (van Hasselt et al. 2016), the Huber loss, n-step returns (the discount is then
gamma^k per sample, k the steps actually summed, so the replay computes it and the loss just
uses it). DQfD's large-margin loss (Hester et al. 2018) on the transitions that carry an
expert's action (demonstrations and labelled steps). Advantage learning's targets (Bellemare et
al. 2016), which widen the gap between the best action's value and the others'. Bootstrapped
DQN's masks (Osband et al. 2016), which give each of several value networks its own share of
the transitions.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.config import TrainConfig
from learner.replay import Batch, TorchBatch


def td_targets(
    reward: torch.Tensor,
    discount: torch.Tensor,
    done: torch.Tensor,
    next_q_target: torch.Tensor,
    next_q_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """y = r + discount * (1 - done) * Q_target(s', a*), shape (B,).

    a* = argmax_a Q_target(s', a) (paper eq. 5), or argmax_a Q_online(s', a) when
    `next_q_online` is given (Double DQN). `done` is 1.0 only for termination: a truncated
    episode bootstraps (docs/design.md §1.6), so the replay stores done = 0 for it.
    `discount` is the per-sample gamma^k of an n-step return.
    """
    batch = reward.shape[0]
    if next_q_target.ndim != 2 or next_q_target.shape[0] != batch:
        raise ValueError(f"next_q_target must be (B={batch}, A), got {tuple(next_q_target.shape)}")
    for name, t in (("reward", reward), ("discount", discount), ("done", done)):
        if t.shape != (batch,):
            raise ValueError(f"{name} must be ({batch},), got {tuple(t.shape)}")
    if next_q_online is None:
        next_value = next_q_target.max(dim=1).values
    else:
        if next_q_online.shape != next_q_target.shape:
            raise ValueError(
                f"next_q_online {tuple(next_q_online.shape)} != "
                f"next_q_target {tuple(next_q_target.shape)}"
            )
        best = next_q_online.argmax(dim=1, keepdim=True)
        next_value = next_q_target.gather(1, best).squeeze(1)
    return reward + discount * (1.0 - done) * next_value


def td_loss(
    q_values: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor, huber: bool = False,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean over the batch of (y - Q(s, a))^2 (paper eq. 5), or of smooth-L1 (beta 1) if `huber`,
    each sample's term times its importance weight when `weights` (prioritized replay) are given.

    The targets are detached: DQN is a semi-gradient method, y is a constant.
    """
    if q_values.ndim != 2 or actions.shape != (q_values.shape[0],):
        raise ValueError(
            f"q_values (B, A) and actions (B,) expected, got {tuple(q_values.shape)} and "
            f"{tuple(actions.shape)}"
        )
    if targets.shape != actions.shape:
        raise ValueError(f"targets must be {tuple(actions.shape)}, got {tuple(targets.shape)}")
    q_taken = q_values.gather(1, actions.long().unsqueeze(1)).squeeze(1)
    targets = targets.detach().to(q_taken.dtype)
    loss = functools.partial(F.smooth_l1_loss, beta=1.0) if huber else F.mse_loss
    if weights is None:
        return loss(q_taken, targets)
    if weights.shape != actions.shape:
        raise ValueError(f"weights must be {tuple(actions.shape)}, got {tuple(weights.shape)}")
    per_sample = loss(q_taken, targets, reduction="none")
    return (per_sample * weights.to(per_sample.dtype)).mean()


def advantage_learning_targets(targets: torch.Tensor, q_target_s: torch.Tensor,
                               actions: torch.Tensor, alpha: float) -> torch.Tensor:
    """Advantage learning's targets (Baird 1999; Bellemare et al. 2016, "Increasing the action
    gap"): y - alpha * (max_b Q_target(s, b) - Q_target(s, a)). The taken action's target is
    lowered by `alpha` times how far it stands below the best one, so the values of actions
    that are not the best move apart from it (the action gap grows by 1 / (1 - alpha)), while
    the best action's target is the Bellman one: the greedy policy's values stay what they
    were, and its choice is harder for small errors of the network to flip."""
    if q_target_s.shape[0] != targets.shape[0] or actions.shape != targets.shape:
        raise ValueError(f"q_target_s (B, A), actions (B,) and targets (B,) expected, got "
                         f"{tuple(q_target_s.shape)}, {tuple(actions.shape)}, "
                         f"{tuple(targets.shape)}")
    taken = q_target_s.gather(1, actions.long().unsqueeze(1)).squeeze(1)
    return targets - alpha * (q_target_s.max(dim=1).values - taken)


DEMO_MARGIN = 0.8
"""DQfD's margin: how far above every other action the demonstrator's should stand."""


def margin_loss(q_values: torch.Tensor, experts: torch.Tensor,
                margin: float = DEMO_MARGIN) -> torch.Tensor:
    """DQfD's supervised term, max_a [Q(s, a) + margin (a != a_E)] - Q(s, a_E) with a_E the
    expert's action (`experts`, -1 where there is none), averaged over the transitions that
    have one (0 for a batch with none). It is 0 where the expert's action already leads every
    other by `margin`."""
    if experts.shape != q_values.shape[:1]:
        raise ValueError(f"experts must be ({q_values.shape[0]},), got {tuple(experts.shape)}")
    has = experts >= 0
    chosen = experts.long().clamp(min=0).unsqueeze(1)
    q_expert = q_values.gather(1, chosen).squeeze(1)
    bonus = torch.full_like(q_values, margin).scatter_(1, chosen, 0.0)
    per_sample = (q_values + bonus).max(dim=1).values - q_expert
    has = has.to(per_sample.dtype)
    return (per_sample * has).sum() / has.sum().clamp(min=1.0)


def bootstrap_masks(stamps: np.ndarray, networks: int, share: float, seed: int) -> np.ndarray:
    """Which network trains on which transition, (networks, B) bool: transition i counts for
    network k with probability `share`, the same every time it is drawn. The draw is a hash
    (SplitMix64's finaliser) of the transition's stamp (its first frame's sequence number,
    unique in a run's replay), k and `seed`, so nothing needs storing beside the replay."""
    z = (np.asarray(stamps, np.uint64)[None, :] * np.uint64(0x9E3779B97F4A7C15)
         + np.arange(1, networks + 1, dtype=np.uint64)[:, None] * np.uint64(0xD1B54A32D192ED03)
         + np.uint64(seed % 2**64))
    for shift, factor in ((30, 0xBF58476D1CE4E5B9), (27, 0x94D049BB133111EB)):
        z = (z ^ (z >> np.uint64(shift))) * np.uint64(factor)
    z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) * 2.0**-53 < share


def masked_batch(batch: TorchBatch, mask: torch.Tensor, share: float) -> TorchBatch:
    """`batch` as one network with bootstrap `mask` (B,) sees it: the transitions it counts
    weigh 1 / `share` (times their importance weights), the others 0 and without an expert's
    action, so the TD loss keeps its expected scale and the margin loss skips them."""
    keep = mask.to(batch.rewards.device)
    scale = keep.to(batch.rewards.dtype) / share
    weights = scale if batch.weights is None else batch.weights * scale
    experts = (None if batch.experts is None
               else torch.where(keep, batch.experts, torch.full_like(batch.experts, -1)))
    return batch._replace(weights=weights, experts=experts)


NextQ = tuple[torch.Tensor, torch.Tensor | None]
"""Q_target(s', .) and, for Double DQN, Q_online(s', .): what the TD target needs of s'."""


def next_q_values(net: nn.Module, next_obs: torch.Tensor,
                  next_state: torch.Tensor | None = None) -> torch.Tensor:
    """`net`'s Q-values of s' (its frames and flight state) as float32, without a graph (the
    targets are constants)."""
    with torch.no_grad():
        return net(next_obs, next_state).float()


def train_step(
    online: nn.Module,
    target: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: Batch | TorchBatch,
    cfg: TrainConfig,
    scaler: torch.amp.GradScaler | None = None,
    next_q: Callable[[], NextQ] | None = None,
) -> dict[str, Any]:
    """One mini-batch update of `online` (paper §III-F); `target` is only read.

    Uses `cfg.double_dqn`, `cfg.huber`, `cfg.grad_clip` (> 0: clip the gradient norm),
    `cfg.demo_loss` (> 0: add `margin_loss` on the batch's transitions with an expert action)
    and `cfg.advantage_learning` (> 0: `advantage_learning_targets`, one more forward pass of
    the target network, on s).
    gamma and n_step are already in the batch (`discounts`), set by the replay buffer.
    Returns `loss`, `q_mean` (mean Q(s, a) of the taken actions, as CleanRL logs) and
    `grad_norm` (before clipping); with prioritized replay (`cfg.per_alpha` > 0) also
    `td_errors`, y - Q(s, a) per sample (a numpy array, the new priorities). Under
    `torch.autocast` the networks compute in the lower precision, the targets and the loss in
    float32; `scaler` (float16) scales the loss.

    `next_q`, if given, returns the Q-values of s' (`NextQ`, from the networks as they are
    now) instead of this function computing them: it is called after the forward pass of s
    and before anything changes `online`, so that another thread can compute them meanwhile
    (the learner's pipeline, `learner.trainer`).
    """
    device = next(online.parameters()).device
    if isinstance(batch, Batch):
        batch = batch.to_torch(device)
    else:
        batch = TorchBatch(*(None if t is None else t.to(device) for t in batch))
    q_values = online(batch.obs, batch.obs_state).float()
    if next_q is None:
        next_q_target = next_q_values(target, batch.next_obs, batch.next_state)
        next_q_online = (next_q_values(online, batch.next_obs, batch.next_state)
                         if cfg.double_dqn else None)
    else:
        next_q_target, next_q_online = next_q()
    targets = td_targets(batch.rewards, batch.discounts, batch.dones, next_q_target,
                         next_q_online)
    if cfg.advantage_learning > 0:
        targets = advantage_learning_targets(
            targets, next_q_values(target, batch.obs, batch.obs_state), batch.actions,
            cfg.advantage_learning)
    loss = td_loss(q_values, batch.actions, targets, huber=cfg.huber, weights=batch.weights)
    if cfg.demo_loss > 0 and batch.experts is not None:
        loss = loss + cfg.demo_loss * margin_loss(q_values, batch.experts)
    optimizer.zero_grad(set_to_none=True)
    scaled = scaler is not None and scaler.is_enabled()
    (scaler.scale(loss) if scaled else loss).backward()
    if scaled:
        scaler.unscale_(optimizer)  # clip and measure the true gradient
    # max_norm=inf only measures the norm (the clip coefficient clamps to 1).
    max_norm = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
    grad_norm = torch.nn.utils.clip_grad_norm_(online.parameters(), max_norm)
    if scaled:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    q_taken = q_values.detach().gather(1, batch.actions.long().unsqueeze(1)).squeeze(1)
    out: dict[str, Any] = {
        "loss": float(loss.item()),
        "q_mean": float(q_taken.mean().item()),
        "grad_norm": float(grad_norm.item()),
    }
    if cfg.per_alpha:  # a bootstrap mask's weights (`masked_batch`) are no priorities
        out["td_errors"] = (targets - q_taken).cpu().numpy()
    return out
