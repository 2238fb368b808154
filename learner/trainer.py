"""The value and target networks and their optimizer: one update, the target copy, their state.

The maths of an update is `learner.losses.train_step` (pure functions of tensors); this class
owns what it updates and counts what it did. Its lock guards the networks and the optimizer,
so a checkpoint taken from another thread sees them between two updates, never during one.

Where and how it computes (`--device`, `--precision`, docs/design.md §2.3):

- the device: the CPU, or CUDA (`common.devices.resolve_device`); batches go there from
  pinned memory without blocking;
- the pipeline (`pipeline=True`): a helper thread draws the next batch while the current one
  trains (what keeps a GPU fed). On a CPU it also computes, alongside the update, the
  Q-values of s' that the TD target needs: the online network's for this batch (while the
  main thread runs the forward pass of s) and the target network's for the next one (while
  the main thread runs the backward pass and the optimizer step). Two threads each running
  single-threaded kernels, meeting twice per update, use a second core that paced actors
  leave idle better than intra-op threads, whose many parallel regions per update each wait
  for the slower thread when an actor takes a core. The maths is the serial update's: each
  Q-value comes from the same weights it would (a target network copied in between is
  noticed, and its Q-values computed again); a batch is drawn one update ahead, from the
  replay as it was then;
- the precision: float32, or mixed precision (`torch.autocast`: bfloat16 on the CPU and on
  CUDA devices that have it, float16 with a gradient scaler on older GPUs). The parameters,
  the optimizer's state, the targets and the loss stay float32; the weights the actors get
  are float32 whatever the precision. "auto" takes mixed precision on CUDA, and on a CPU
  only where it measurably pays: a CPU with bfloat16 instructions, where a short probe
  at start finds its update at least `AUTO_GAIN` times faster than float32's.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from common.config import TrainConfig
from common.devices import PRECISIONS
from common.ensemble import QEnsemble, as_one, members_of, network_of
from common.network import QNetwork, initialise, named_arrays, shrink_perturb
from learner.augment import random_mirror, random_shift
from learner.losses import NextQ, bootstrap_masks, masked_batch, next_q_values, train_step
from learner.replay import Batch, TorchBatch

log = logging.getLogger("quadnav.learner")

AUTO_GAIN = 1.15
"""On a CPU, "auto" takes bfloat16 only if an update is at least this many times faster."""


def cpu_has_bf16() -> bool:
    """Whether this CPU has bfloat16 instructions (AVX-512 BF16 or AMX), per /proc/cpuinfo."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def resolve_precision(name: str, device: torch.device, cfg: TrainConfig) -> str:
    """`--precision` for `device`: "fp32", "bf16" or "fp16" (CUDA only)."""
    if name not in PRECISIONS:
        raise ValueError(f"unknown precision {name!r} (one of {', '.join(PRECISIONS)})")
    cuda = device.type == "cuda"
    if name == "fp16" and not cuda:
        raise ValueError("--precision fp16 is for CUDA; on a CPU use bf16")
    if name != "auto":
        return name
    if cuda:
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    if not cpu_has_bf16():
        return "fp32"
    fp32, bf16 = (_probe(cfg, device, p) for p in ("fp32", "bf16"))
    choice = "bf16" if fp32 >= AUTO_GAIN * bf16 else "fp32"
    log.info("precision auto: an update takes %.1f ms in fp32, %.1f ms in bf16: %s",
             fp32 * 1e3, bf16 * 1e3, choice)
    return choice


def _probe(cfg: TrainConfig, device: torch.device, precision: str, n: int = 4) -> float:
    """Median seconds of `n` updates of throwaway networks on a random batch."""
    rng = np.random.default_rng(0)
    size = cfg.batch_size
    batch = Batch(obs=rng.integers(0, 256, (size, 4, 80, 80), dtype=np.uint8),
                  actions=rng.integers(0, 13, size), rewards=np.zeros(size, np.float32),
                  next_obs=rng.integers(0, 256, (size, 4, 80, 80), dtype=np.uint8),
                  dones=np.zeros(size, np.float32), discounts=np.full(size, 0.99, np.float32),
                  obs_state=np.zeros((size, 3), np.float32),
                  next_state=np.zeros((size, 3), np.float32))
    with torch.random.fork_rng(devices=[]):
        probe = Trainer(cfg, device=device, precision=precision)
    times = []
    for _ in range(n + 1):
        began = time.perf_counter()
        probe.update(batch)
        times.append(time.perf_counter() - began)
    return float(np.median(times[1:]))


class Trainer:
    """Online and target `QNetwork`s and Adam (paper §III-F), on a device, in a precision.

    With `networks` > 1, `online` and `target` are `QEnsemble`s: each value network has its
    own first weights and its own target network, and each update trains every one of them
    on the same batch, as a run of its own would (its own loss, its own gradient clip; one
    Adam over them all is K independent ones, Adam being per parameter). What flies is their
    mean Q-value."""

    def __init__(self, cfg: TrainConfig, seed: int = 0, *,
                 device: torch.device | str = "cpu", precision: str = "fp32",
                 pipeline: bool = False) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        if precision not in ("fp32", "bf16", "fp16"):
            raise ValueError(f"precision must be fp32, bf16 or fp16, not {precision!r}")
        self.precision = precision
        self._init_seed = seed if cfg.init_seed < 0 else cfg.init_seed
        torch.manual_seed(self._init_seed)  # the first weights
        self._rng = np.random.default_rng([seed, 1])  # the augmentation's draws
        self.online = self._draw().to(self.device)
        self.target = network_of(cfg).to(self.device)
        self.target.load_state_dict(self.online.state_dict())
        self.ema: QNetwork | QEnsemble | None = None
        """With `policy_ema`: the moving average of `online` that checkpoints hold as what
        flies (`common.protocol.checkpoint.load_policy`)."""
        if cfg.policy_ema:
            self.ema = network_of(cfg).to(self.device).requires_grad_(False)
            self.ema.load_state_dict(self.online.state_dict())
        # fused: one kernel for the whole step; a bf16 update on 2 threads of an Intel Xeon
        # took 20.3-21.8 ms with it against 23.5 ms with the default (foreach)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr,
                                          eps=cfg.adam_eps, fused=True)
        self._autocast_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=precision == "fp16")
        self.updates = 0
        self.target_syncs = 0
        self.resets = 0
        self.loss = math.nan
        self.q_mean = math.nan
        self.lock = threading.Lock()
        # The target network's writers (copies, loads) against the helper's target forwards,
        # which run while an update holds `lock`; `_target_version` counts the writes.
        self._target_lock = threading.Lock()
        self._target_version = 0
        self._helper: ThreadPoolExecutor | None = None
        self._ahead: Future[_Ready] | None = None
        self._forwards_alongside = pipeline and self.device.type == "cpu"
        if pipeline:
            self._helper = ThreadPoolExecutor(1, thread_name_prefix="trainer-helper",
                                              initializer=_helper_thread_setup,
                                              initargs=(torch.get_num_threads(),))

    def update(self, batch: Batch) -> dict[str, Any]:
        """One mini-batch update on `batch`, in this thread alone; returns `train_step`'s
        loss, q_mean and grad_norm (and the TD errors of a prioritized batch)."""
        return self._train(self._prepare(lambda: batch, ahead=False), None)

    def step(self, sample: Callable[[], Batch]) -> tuple[Batch, dict[str, Any]]:
        """One update on the next batch `sample` draws: that batch and `update`'s result.

        With the pipeline, the batch was drawn during the update before, and the one after
        is drawn (by `sample`, in the helper thread) during this one."""
        if self._helper is None:
            batch = sample()
            return batch, self.update(batch)
        ready = self._ahead.result() if self._ahead is not None else self._prepare(sample)
        online_next: Future[torch.Tensor] | None = None
        if self._forwards_alongside and self.cfg.double_dqn:  # first: the update waits for it
            online_next = self._helper.submit(self._forward, self.online, ready.tensors)
        self._ahead = self._helper.submit(self._prepare, sample)

        target_q: list[torch.Tensor] = []

        def next_q(k: int) -> NextQ:
            """Network k's: its target's Q-values of s' and, for Double DQN, its own. Each
            network's online weights change only in its own step, so those computed before
            the update are still its own."""
            if not target_q:
                computed = ready.next_q_target  # from the target of then (-1: none computed)
                if ready.target_version != self._target_version:
                    computed = self._forward(self.target, ready.tensors)
                target_q.append(computed)
            return target_q[0][k], None if online_next is None else online_next.result()[k]

        return ready.batch, self._train(ready, next_q if self._forwards_alongside else None)

    def close(self) -> None:
        """Stop the helper thread (after the batch it is drawing)."""
        if self._helper is not None:
            self._helper.shutdown(wait=True, cancel_futures=True)

    def _prepare(self, sample: Callable[[], Batch], ahead: bool = True) -> _Ready:
        """The next batch, augmented and on the device; drawn ahead with forwards alongside,
        also the target network's Q-values of its s' and the target's version they are of."""
        drawn = batch = sample()
        if self.cfg.augment_mirror:  # before the shift: a mirrored stack is shifted like any
            batch = random_mirror(batch, self._rng)
        if self.cfg.augment_shift:  # DrQ: obs and next_obs shifted apart
            batch = batch._replace(
                obs=random_shift(batch.obs, self.cfg.augment_shift, self._rng),
                next_obs=random_shift(batch.next_obs, self.cfg.augment_shift, self._rng))
        tensors = batch.to_torch(self.device)
        if not (ahead and self._forwards_alongside) or self.cfg.target_tau:
            # a Polyak target moves after every update: Q-values computed ahead from it would
            # always be one move old and computed again
            return _Ready(drawn, tensors, None, -1)
        with self._target_lock:
            return _Ready(drawn, tensors, self._forward(self.target, tensors),
                          self._target_version)

    def _forward(self, net: QNetwork | QEnsemble, batch: TorchBatch) -> torch.Tensor:
        """Each of `net`'s networks' Q-values of the batch's s', (networks, B, A), in the
        trainer's precision."""
        with self._precision():
            return torch.stack([next_q_values(m, batch.next_obs, batch.next_state)
                                for m in members_of(net)])

    def _draw(self) -> QNetwork | QEnsemble:
        """Fresh networks of the configuration, drawn from torch's RNG (`weight_init`)."""
        return as_one([initialise(QNetwork.of(self.cfg), self.cfg.weight_init)
                       for _ in range(self.cfg.networks)])

    def _train(self, ready: _Ready, next_q: Callable[[int], NextQ] | None) -> dict[str, Any]:
        with self.lock, self._precision():
            pairs = zip(members_of(self.online), members_of(self.target), strict=True)
            batches = self._per_network(ready)
            outs = [train_step(online, target, self.optimizer, batches[k], self.cfg,
                               self.scaler, _of_network(next_q, k))
                    for k, (online, target) in enumerate(pairs)]
            out = outs[0] if len(outs) == 1 else _mean_of(outs)
            self.updates += 1
            if self.cfg.target_tau:
                self._soft_update()
            if self.ema is not None:
                with torch.no_grad():
                    torch._foreach_lerp_(list(self.ema.parameters()),
                                         list(self.online.parameters()), self.cfg.policy_ema)
        self.loss, self.q_mean = out["loss"], out["q_mean"]
        return out

    def _per_network(self, ready: _Ready) -> list[TorchBatch]:
        """The batch as each network trains on it: the same, or with `bootstrap` < 1 each
        network's share of it (`masked_batch`). A batch without stamps (made by hand, not
        drawn from a replay) is masked by its positions."""
        k, share = self.cfg.networks, self.cfg.bootstrap
        if k == 1 or share >= 1.0:
            return [ready.tensors] * k
        stamps = ready.batch.stamps
        if stamps is None:
            stamps = np.arange(len(ready.batch.actions))
        masks = torch.from_numpy(bootstrap_masks(stamps, k, share, self._init_seed))
        return [masked_batch(ready.tensors, m, share) for m in masks]

    @contextlib.contextmanager
    def _precision(self) -> Iterator[None]:
        """Autocast to the trainer's precision (a per-thread setting)."""
        with torch.autocast(self.device.type, dtype=self._autocast_dtype,
                            enabled=self._autocast_dtype is not None):
            yield

    def set_lr(self, lr: float) -> None:
        """The learning rate of the updates from now on."""
        with self.lock:
            for group in self.optimizer.param_groups:
                group["lr"] = lr

    def _soft_update(self) -> None:
        """Polyak: target <- target + tau * (online - target), in float32 (`target_tau`).

        Each move is a new target version, so the pipeline does not compute the target's
        Q-values of s' ahead (`_prepare`) and the updates stay those of the pipeline's
        absence, bit for bit."""
        with self._target_lock, torch.no_grad():
            torch._foreach_lerp_(list(self.target.parameters()),
                                 list(self.online.parameters()), self.cfg.target_tau)
            self._target_version += 1

    def sync_target(self, env_steps: int) -> bool:
        """Copy the value network into the target once per `target_every` env steps of the
        cluster (paper §III-F); True when it copied. Never with a Polyak target
        (`target_tau`), which moves after every update instead."""
        syncs = env_steps // self.cfg.target_every
        if self.cfg.target_tau or syncs <= self.target_syncs:
            return False
        self.copy_target()
        self.target_syncs = syncs
        return True

    def copy_target(self) -> None:
        """The target network takes the value network's weights now."""
        with self.lock, self._target_lock:
            self.target.load_state_dict(self.online.state_dict())
            self._target_version += 1

    def reset(self) -> None:
        """BBF's reset (`reset_every`): the value network shrinks and perturbs towards a fresh
        draw (`common.network.shrink_perturb`), the target network (and the averaged policy)
        takes its weights, and Adam's moments start over. The fresh draw is the run's own:
        seeded by the networks' seed and the reset's number."""
        seed = int(np.random.SeedSequence([self._init_seed, 2, self.resets]).generate_state(1)[0])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            fresh = self._draw()
        with self.lock, self._target_lock:
            for net, drawn in zip(members_of(self.online), members_of(fresh), strict=True):
                shrink_perturb(net, drawn)
            self.target.load_state_dict(self.online.state_dict())
            self._target_version += 1
            if self.ema is not None:
                self.ema.load_state_dict(self.online.state_dict())
            self.optimizer.state.clear()
            self.resets += 1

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
                    **({"ema": _copy(self.ema.state_dict())} if self.ema is not None else {}),
                    "optimizer": _copy(self.optimizer.state_dict()),
                    **({"scaler": self.scaler.state_dict()} if self.scaler.is_enabled() else {}),
                    "updates": self.updates, "target_syncs": self.target_syncs,
                    "resets": self.resets}

    def policy_state_dict(self) -> dict[str, Any]:
        """Copies of the networks a policy file holds (`online`, and `ema` where kept)."""
        with self.lock:
            return {"online": _copy(self.online.state_dict()),
                    **({"ema": _copy(self.ema.state_dict())} if self.ema is not None else {})}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Raises `RuntimeError`, `ValueError` or `KeyError` when `state` does not fit."""
        with self.lock, self._target_lock:
            self.online.load_state_dict(state["online"])
            self.target.load_state_dict(state["target"])
            self._target_version += 1
            if self.ema is not None:  # a run resumed with policy_ema newly set starts it here
                self.ema.load_state_dict(state.get("ema", state["online"]))
            self.optimizer.load_state_dict(state["optimizer"])
            if self.scaler.is_enabled() and "scaler" in state:
                self.scaler.load_state_dict(state["scaler"])
            self.updates = int(state.get("updates", 0))
            self.target_syncs = int(state.get("target_syncs", 0))
            self.resets = int(state.get("resets", 0))


class _Ready(NamedTuple):
    """A batch ready to train on: as drawn (its replay indices), and augmented on the device;
    the target networks' Q-values of its s' (`Trainer._forward`) if computed ahead, from
    `target_version`."""

    batch: Batch
    tensors: TorchBatch
    next_q_target: torch.Tensor | None
    target_version: int


def _of_network(next_q: Callable[[int], NextQ] | None, k: int) -> Callable[[], NextQ] | None:
    """`next_q` for network k alone (None: the update computes them itself)."""
    return None if next_q is None else functools.partial(next_q, k)


def _mean_of(outs: list[dict[str, Any]]) -> dict[str, Any]:
    """The networks' `train_step` results as one: the means of their loss, Q-value and
    gradient norm; for a prioritized batch, the mean of their TD errors' magnitudes (the
    priorities take magnitudes)."""
    out: dict[str, Any] = {k: float(np.mean([o[k] for o in outs]))
                           for k in ("loss", "q_mean", "grad_norm")}
    if "td_errors" in outs[0]:
        out["td_errors"] = np.mean([np.abs(o["td_errors"]) for o in outs], axis=0)
    return out


def _helper_thread_setup(threads: int) -> None:
    """The helper thread computes as the learner's thread does: intra-op threads and
    denormals flushed to zero are per-thread settings (see learner.main)."""
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)


def _copy(x: Any) -> Any:
    """A deep copy of tensors in nested dicts and lists (state dicts share their storage)."""
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", copy=True)  # checkpoints load anywhere
    if isinstance(x, dict):
        return {k: _copy(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_copy(v) for v in x]
    return x
