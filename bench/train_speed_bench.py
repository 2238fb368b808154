"""How fast the learner trains in a real cluster, against a bare update.

Figure: the learner's updates/s in a cluster of a learner and 2 actors (real processes over
Zenoh on loopback) with the `improved` preset (one update per 2 env steps, actors paced to
the learner), run as `quadnav up` runs them: the learner with its defaults (the pipeline on
the two cores, the precision `auto` picks), the actors `nice`d; from `learner_stats.json`
after a warm-up. Reference: 1 / the time of a bare update of the same network, loss and
optimizer on one ready-made batch, float32 and one thread, in this process (what the learner
did before it used the idle core and mixed precision). `ratio` = figure / reference (target
>= 2). The full run also measures the same cluster as it ran before: the learner on one
thread in float32 without the pipeline, the actors at the learner's priority
(`before_updates_per_s`).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from bench.cluster_bench import _cluster
from bench.update_bench import _full_replay, _nets, _time
from common.config import load_config
from learner.losses import train_step


def run(quick: bool = False) -> dict[str, float | str]:
    warmup, window = (40.0, 30.0) if quick else (60.0, 120.0)
    with tempfile.TemporaryDirectory() as tmp:
        steps_s, updates_s = _cluster(Path(tmp), warmup, window, preset="improved")
    before = {}
    if not quick:
        with tempfile.TemporaryDirectory() as tmp:
            _, before_s = _cluster(Path(tmp), warmup, window, preset="improved",
                                   learner_args=("--no-pipeline", "--torch-threads", "1",
                                                 "--precision", "fp32"), actor_nice=0)
        before = {"before_updates_per_s": round(before_s, 2)}
    torch.set_num_threads(1)
    cfg = load_config("improved")
    ready = _full_replay(5000).sample(cfg.batch_size).to_torch()
    bare = _time(lambda: train_step(*_nets(1), ready, cfg), 20 if quick else 60)
    return {"value": round(updates_s, 2), "unit": "updates/s (2 actors, improved preset)",
            "reference": round(1 / bare, 2), "ratio": round(updates_s * bare, 3),
            "env_steps_per_s": round(steps_s, 1), "bare_update_ms": round(bare * 1e3, 1),
            **before}
