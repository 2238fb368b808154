"""Whole-cluster throughput: 2 actors + learner as real processes over Zenoh on loopback.

Figure: env steps/s over all actors with the `paper` preset (one update per 50 env steps,
target copy every 500), measured from `learner_stats.json` after a warm-up, together with the
learner's updates/s; the processes as `quadnav up` runs them (the actors `nice`d).
Reference (the peer): Stable-Baselines3's single-process `DQN` on the same env and network
with the same schedule (`bench/sb3_peer.py`), measured in the same run.
`ratio` = figure / reference (target >= 1.6). A second peer, the same DQN with 2 envs in
subprocesses (so that it uses the second core too), gives `reference_2env` and `ratio_2env`.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import sb3_peer
from common.runtime import free_port, stop_processes
from deploy.cluster import ACTOR_NICE

ACTORS = 2


def run(quick: bool = False) -> dict[str, float | str]:
    warmup, window = (15.0, 20.0) if quick else (30.0, 120.0)
    with tempfile.TemporaryDirectory() as tmp:
        steps_s, updates_s = _cluster(Path(tmp), warmup, window)
    measured = 400 if quick else 2000
    reference = sb3_peer.steps_per_s(warmup=600, measured=measured)
    two_envs = sb3_peer.steps_per_s(warmup=600, measured=measured, envs=2)
    return {"value": round(steps_s, 1), "unit": "env steps/s (2 actors, paper preset)",
            "reference": round(reference, 1), "ratio": round(steps_s / reference, 3),
            "reference_2env": round(two_envs, 1), "ratio_2env": round(steps_s / two_envs, 3),
            "learner_updates_per_s": round(updates_s, 2)}


def _cluster(tmp: Path, warmup: float, window: float, preset: str = "paper",
             learner_args: tuple[str, ...] = (),
             actor_nice: int = ACTOR_NICE) -> tuple[float, float]:
    """Env steps/s and updates/s of a learner and `ACTORS` actors with `preset`, over
    `window` s after `warmup` s; the actors at `quadnav up`'s priority unless told."""
    port = free_port()
    config = tmp / "long.toml"
    config.write_text("flights = 1000000\n")
    endpoint, ns = f"tcp/127.0.0.1:{port}", f"bench{port}"
    common = ["--preset", preset, "--config", str(config), "--namespace", ns]
    procs = [subprocess.Popen([sys.executable, "-m", "learner.main", "--run-dir",
                               str(tmp / "run"), "--listen", endpoint, *common,
                               *learner_args],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    procs += [subprocess.Popen([sys.executable, "-m", "actors.main", "--id", str(i),
                                "--nice", str(actor_nice), "--connect", endpoint, *common],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
              for i in range(ACTORS)]
    stats_file = tmp / "run" / "learner_stats.json"
    try:
        time.sleep(warmup)  # the measurement window itself, not a synchronisation
        first = json.loads(stats_file.read_text())
        time.sleep(window)
        last = json.loads(stats_file.read_text())
    finally:
        stop_processes(procs)
    span = last["time"] - first["time"]
    return ((last["env_steps"] - first["env_steps"]) / span,
            (last["updates"] - first["updates"]) / span)
