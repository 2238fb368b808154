"""What a checkpoint with its replay costs training, and how long a resume takes.

Figure: the longest pause of the training thread while a checkpoint with a full replay (the
paper preset's 50,000 transitions, random frames) is written by another thread, as the
learner's ingest thread writes it: the longest gap between two updates during the save, less
the median gap between updates without a save. Reference: the 100 ms a save may pause
training. Also reported: the save's wall time, the resume time (`learner.state.restore`
into a fresh trainer, ledger and replay), and the file sizes. Single-threaded torch, as the
learner.
"""

from __future__ import annotations

import statistics
import tempfile
import threading
import time
from pathlib import Path

import torch

from bench.update_bench import _full_replay
from common.config import load_config
from learner import state
from learner.ledger import Ledger
from learner.replay import ReplayBuffer
from learner.trainer import Trainer


def run(quick: bool = False) -> dict[str, float | str]:
    torch.set_num_threads(1)
    cfg = load_config("paper")
    replay = _full_replay(cfg.replay_capacity)
    trainer, ledger = Trainer(cfg, seed=0), Ledger(cfg.checkpoint_every)
    saves = 1 if quick else 3
    ends: list[float] = []
    windows: list[tuple[float, float]] = []
    stop = threading.Event()

    def train() -> None:
        while not stop.is_set():
            trainer.update(replay.sample(cfg.batch_size))
            ends.append(time.perf_counter())

    thread = threading.Thread(target=train, name="training")
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp)
        thread.start()
        try:
            time.sleep(2.0)  # gaps without a save
            for i in range(saves):
                began = time.perf_counter()
                saved = state.save(run_dir, 100 * (i + 1), trainer, ledger, i + 1, cfg, replay)
                windows.append((began, time.perf_counter()))
                time.sleep(1.0)
        finally:
            stop.set()
            thread.join()
        replay_mb = sum(p.stat().st_size for p in (run_dir / "replay").iterdir()) / 1e6
        checkpoint_mb = saved.path.stat().st_size / 1e6
        began = time.perf_counter()
        fresh = ReplayBuffer(cfg.replay_capacity, n_step=cfg.n_step, gamma=cfg.gamma)
        state.restore(run_dir, Trainer(cfg), Ledger(cfg.checkpoint_every), fresh)
        resume_s = time.perf_counter() - began
    assert len(fresh) == len(replay)
    gaps = [b - a for a, b in zip(ends, ends[1:], strict=False)]
    quiet = [g for (a, b), g in zip(zip(ends, ends[1:], strict=False), gaps, strict=True)
             if b < windows[0][0]]
    during = [g for (a, b), g in zip(zip(ends, ends[1:], strict=False), gaps, strict=True)
              if any(b > w0 and a < w1 for w0, w1 in windows)]
    usual = statistics.median(quiet)
    pause = max(during) - usual
    return {"value": round(pause * 1e3, 1), "unit": "ms of training paused per checkpoint",
            "reference": 100.0, "ratio": round(pause * 1e3 / 100.0, 3),
            "update_ms": round(usual * 1e3, 1),
            "save_s": round(max(w1 - w0 for w0, w1 in windows), 2),
            "resume_s": round(resume_s, 2), "replay_transitions": len(replay),
            "replay_mb": round(replay_mb, 1), "checkpoint_mb": round(checkpoint_mb, 1)}
