"""Soak: does memory stay bounded over a long run?

A cluster of real processes over Zenoh on loopback, a learner and 2 actors, runs for 10 minutes
(`quick`: 30 s) with the `smoke` preset made endless (`flights` = 10^6; replay capacity 1000, so
the replay is full long before the warm-up ends, and a checkpoint every 500 flights, so the
disk does not fill). Every few seconds the resident set size (`VmRSS` in `/proc/PID/status`)
of every process is sampled.

Figure: the worst process's RSS growth after the warm-up (the first 20 % of the run, when the
replay fills, the networks and Zenoh's buffers are allocated): the median RSS over the last
10 % of the run against the median over the 10 % after the warm-up, in %. Reference: 10 % (the
target: a leak grows without bound, a bounded process levels off). `ratio` = value / reference
(<= 1 is bounded). The per-process figures are in `processes` and printed on stderr.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.runtime import free_port, stop_processes

ACTORS = 2
TARGET_GROWTH_PCT = 10.0
WARMUP_SHARE = 0.2
CONFIG = {"flights": 1_000_000, "replay_capacity": 1000, "checkpoint_every": 500}


def run(quick: bool = False) -> dict:
    duration, period = (30.0, 2.0) if quick else (600.0, 5.0)
    with tempfile.TemporaryDirectory(prefix="quadnav-soak-") as tmp:
        samples, stats = _soak(Path(tmp), duration, period)
    growth = {name: _growth(series, duration) for name, series in samples.items()}
    for name, g in growth.items():
        print(f"soak: {name:8s} RSS {g['rss_after_warmup_mb']:8.1f} MB after warm-up -> "
              f"{g['rss_end_mb']:8.1f} MB at the end ({g['growth_pct']:+.1f} %; peak "
              f"{g['rss_peak_mb']:.1f} MB)", file=sys.stderr)
    worst = max(g["growth_pct"] for g in growth.values())
    return {"value": round(worst, 2), "unit": "% RSS growth after warm-up (worst process)",
            "reference": TARGET_GROWTH_PCT, "ratio": round(worst / TARGET_GROWTH_PCT, 3),
            "duration_s": duration, "processes": growth,
            "env_steps": stats.get("env_steps"), "updates": stats.get("updates"),
            "replay_size": stats.get("replay_size")}


def _growth(series: list[tuple[float, float]], duration: float) -> dict[str, float]:
    """RSS growth (%) from just after the warm-up to the end of the run."""
    start = [rss for t, rss in series if WARMUP_SHARE * duration <= t
             < (WARMUP_SHARE + 0.1) * duration]
    end = [rss for t, rss in series if t >= 0.9 * duration]
    if not start or not end:
        raise RuntimeError("too few RSS samples for the soak's windows")
    a, b = statistics.median(start), statistics.median(end)
    return {"rss_after_warmup_mb": round(a, 1), "rss_end_mb": round(b, 1),
            "rss_peak_mb": round(max(rss for _, rss in series), 1),
            "growth_pct": round(100.0 * (b - a) / a, 2)}


def rss_mb(pid: int) -> float:
    """A process's resident set size in MiB, from `/proc/PID/status` (`VmRSS`, in kB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def _soak(tmp: Path, duration: float, period: float):
    port = free_port()
    config = tmp / "soak.toml"
    config.write_text("".join(f"{k} = {v}\n" for k, v in CONFIG.items()))
    endpoint, ns = f"tcp/127.0.0.1:{port}", f"soak{port}"
    common = ["--preset", "smoke", "--config", str(config), "--namespace", ns]
    run_dir = tmp / "run"
    commands = {"learner": ["learner.main", "--run-dir", str(run_dir), "--listen", endpoint]}
    commands.update({f"actor-{i}": ["actors.main", "--id", str(i), "--connect",
                                    endpoint]
                     for i in range(ACTORS)})
    procs: dict[str, subprocess.Popen] = {}
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in commands}
    try:
        for name, (module, *args) in commands.items():
            with open(tmp / f"{name}.err", "w") as err:
                procs[name] = subprocess.Popen(
                    [sys.executable, "-m", module, *args, *common],
                    stdout=subprocess.DEVNULL, stderr=err)
        t0 = time.monotonic()
        while (now := time.monotonic() - t0) < duration:
            for name, proc in procs.items():
                if proc.poll() is not None:
                    tail = (tmp / f"{name}.err").read_text()[-2000:]
                    raise RuntimeError(f"soak: {name} exited with {proc.returncode}:\n{tail}")
                samples[name].append((now, rss_mb(proc.pid)))
            time.sleep(period)  # the sampling period, not a synchronisation
        stats = json.loads((run_dir / "learner_stats.json").read_text())
    finally:
        stop_processes(procs.values())
    return samples, stats


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv)), flush=True)
