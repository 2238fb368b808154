"""What the learner tells the people watching it: `learner_stats.json` and TensorBoard curves.

`RUN_DIR/learner_stats.json` is rewritten (atomically) every `STATS_PERIOD_S`: the ledger's
counters and per-actor details, the trainer's counts, rates over the last 30 s, and whether
the run is finished. `quadnav up`, the tests and operators read it.

The stats also give the training flights' own outcomes over the network's last
`RECENT_FLIGHTS` flights, exploration included: the mean return and the share that collided
and that reached the goal (`recent_collision_rate`, `recent_success_rate`); the planner's
demonstration flights (`demo_fraction`) are apart, the share of their last `RECENT_FLIGHTS`
that collided in `recent_planner_collision_rate`. They are not test figures, which only the
evaluator makes.

TensorBoard event files go to `RUN_DIR/tensorboard`, with namespaced tags: `train/` (loss,
q_mean, epsilon, updates_per_s, env_steps_per_s, replay_size), `actor/` (episode_return,
episode_steps, steps_per_s, and collided and reached_goal as 0 or 1 per flight of the
network), `planner/` (collided and reached_goal of each demonstration flight),
`transport/` (transitions received, lost, dropped, messages rejected) and `eval/`
(collision_rate, success_rate, timeout_rate, reward_per_step_mean, by training flights).
TensorBoard is an optional extra (`pip install 'quadnav[tensorboard]'`); without it the
learner says so once and trains on.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from common.protocol import wire
from common.runtime import atomic_write

log = logging.getLogger("quadnav.learner")

STATS_FILE = "learner_stats.json"
STATS_PERIOD_S = 1.0
"""How often `learner_stats.json` is rewritten. Our choice."""
RATE_WINDOW_S = 30.0
"""The rates in the stats are over this much recent time."""
RECENT_FLIGHTS = 100
"""The stats' return and outcome rates are over this many latest training flights."""
_EVAL_CURVES = ("collision_rate", "success_rate", "timeout_rate", "reward_per_step_mean")
_STATS_CURVES = (("train/env_steps_per_s", "env_steps_per_s"),
                 ("train/updates_per_s", "updates_per_s"),
                 ("train/replay_size", "replay_size"),
                 ("transport/transitions_received", "transitions_received"),
                 ("transport/transitions_lost", "transitions_lost"),
                 ("transport/transitions_dropped", "transitions_dropped"),
                 ("transport/messages_rejected", "messages_rejected"))


class Scalars:
    """TensorBoard scalars, or nothing when tensorboard is not installed."""

    def __init__(self, log_dir: str | Path) -> None:
        self._lock = threading.Lock()
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log.info("tensorboard is not installed: no training curves "
                     "(pip install 'quadnav[tensorboard]')")
            self._writer = None
        else:
            self._writer = SummaryWriter(str(log_dir), flush_secs=5)

    def add(self, tag: str, value: float | None, step: int) -> None:
        if self._writer is not None and value is not None:
            with self._lock:
                self._writer.add_scalar(tag, value, step)

    def close(self) -> None:
        if self._writer is not None:
            with self._lock:
                self._writer.close()


class LearnerStats:
    """Composes and writes `learner_stats.json`; feeds the TensorBoard curves."""

    def __init__(self, run_dir: str | Path) -> None:
        self.path = Path(run_dir) / STATS_FILE
        self.scalars = Scalars(Path(run_dir) / "tensorboard")
        self._started_at = time.monotonic()
        self._rates: collections.deque[tuple[float, int, int]] = collections.deque(maxlen=64)
        self._flights: collections.deque[wire.EpisodeSummary] = collections.deque(
            maxlen=RECENT_FLIGHTS)  # the network's
        self._demonstrations: collections.deque[wire.EpisodeSummary] = collections.deque(
            maxlen=RECENT_FLIGHTS)
        self._flights_lock = threading.Lock()  # the metrics server reads them from its thread

    def on_episode(self, summary: wire.EpisodeSummary, env_steps: int) -> None:
        with self._flights_lock:
            (self._demonstrations if summary.demonstration else self._flights).append(summary)
        self.scalars.add("actor/steps_per_s", summary.steps_per_s, env_steps)
        flown_by = "planner" if summary.demonstration else "actor"
        self.scalars.add(f"{flown_by}/collided", float(summary.collided), env_steps)
        self.scalars.add(f"{flown_by}/reached_goal", float(summary.reached_goal), env_steps)
        if not summary.demonstration:
            self.scalars.add("actor/episode_return", summary.episode_return, env_steps)
            self.scalars.add("actor/episode_steps", summary.steps, env_steps)

    def on_update(self, out: dict[str, Any], epsilon: float, env_steps: int) -> None:
        self.scalars.add("train/loss", out["loss"], env_steps)
        self.scalars.add("train/q_mean", out["q_mean"], env_steps)
        self.scalars.add("train/epsilon", epsilon, env_steps)

    def on_eval_report(self, report: wire.EvalReport) -> None:
        """The evaluator's results, as `eval/` curves over training flights (paper Fig. 3-4)."""
        for name in _EVAL_CURVES:
            if name in report.metrics:
                self.scalars.add(f"eval/{name}", report.metrics[name], report.flights_trained)

    def recent(self) -> dict[str, float | None]:
        """The network's last `RECENT_FLIGHTS` training flights' mean return and the share of
        them that collided and that reached the goal, and the share of the planner's last
        demonstrations that collided (each None before its first flight)."""
        with self._flights_lock:
            flights, demonstrations = list(self._flights), list(self._demonstrations)
        return {"episode_return_mean": _mean(f.episode_return for f in flights),
                "recent_collision_rate": _mean(f.collided for f in flights),
                "recent_success_rate": _mean(f.reached_goal for f in flights),
                "recent_planner_collision_rate": _mean(f.collided for f in demonstrations)}

    def compose(self, ledger: dict[str, Any], **learner: Any) -> dict[str, Any]:
        """The stats: the ledger's snapshot, the learner's other figures (`learner`: updates,
        weights_version, replay_size, epsilon, loss, finished, ...) and recent rates."""
        now = time.monotonic()
        stats = {**ledger, **learner}
        self._rates.append((now, stats["env_steps"], stats["updates"]))
        while len(self._rates) > 2 and now - self._rates[0][0] > RATE_WINDOW_S:
            self._rates.popleft()
        t0, steps0, updates0 = self._rates[0]
        span = now - t0
        stats.update(
            loss=_finite(stats.get("loss")), q_mean=_finite(stats.get("q_mean")), **self.recent(),
            env_steps_per_s=round((stats["env_steps"] - steps0) / span, 2) if span else 0.0,
            updates_per_s=round((stats["updates"] - updates0) / span, 3) if span else 0.0,
            uptime_s=round(now - self._started_at, 1), pid=os.getpid(), time=time.time())
        return stats

    def write(self, stats: dict[str, Any]) -> None:
        """Rewrite `learner_stats.json` atomically, and log its rates as curves."""
        atomic_write(self.path, json.dumps(stats, indent=1))
        for tag, name in _STATS_CURVES:
            self.scalars.add(tag, stats[name], stats["env_steps"])

    def close(self) -> None:
        self.scalars.close()


def _finite(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def _mean(values: Iterable[float]) -> float | None:
    values = list(values)
    return sum(values) / len(values) if values else None
