"""Training curves as TensorBoard event files in `RUN_DIR/tensorboard` (STYLE.md §9).

Namespaced tags: `train/` (loss, q_mean, epsilon, updates_per_s, env_steps_per_s, replay_size),
`actor/` (episode_return, episode_steps, steps_per_s), `transport/` (transitions received,
lost, dropped, messages rejected) and `eval/` (collision_rate, success_rate, reward_per_step,
by training flights). TensorBoard is an optional extra (`pip install 'quadnav[tensorboard]'`);
without it the learner says so once and trains on.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

log = logging.getLogger("quadnav.learner")


class Scalars:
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

    @property
    def enabled(self) -> bool:
        return self._writer is not None

    def add(self, tag: str, value: float, step: int) -> None:
        if self._writer is not None and value is not None:
            with self._lock:
                self._writer.add_scalar(tag, value, step)

    def close(self) -> None:
        if self._writer is not None:
            with self._lock:
                self._writer.close()
