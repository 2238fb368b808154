"""Learner ingest capacity with synthetic actors.

Figure: transitions/s the real `learner` process (paper preset, training as it would)
ingests from 2 synthetic actor processes (`bench.synthetic_actor`: real messages, no
rendering) publishing as fast as BLOCK congestion control lets them, over Zenoh on loopback;
the run fails unless every transition sent is accounted for (received + lost) and none is
lost or dropped. Reference: a target of 5,000 transitions/s. `ratio` = figure /
reference (>= 1 meets it).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.runtime import free_port, stop_processes

TARGET = 5000.0
ACTORS = 2


def run(quick: bool = False) -> dict[str, float | str]:
    seconds = 10.0 if quick else 30.0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        port = free_port()
        endpoint, ns = f"tcp/127.0.0.1:{port}", f"ingest{port}"
        (tmp / "long.toml").write_text("flights = 100000000\ncheckpoint_every = 100000000\n")
        learner = subprocess.Popen(
            [sys.executable, "-m", "learner.main", "--run-dir", str(tmp / "run"), "--listen",
             endpoint, "--preset", "paper", "--config", str(tmp / "long.toml"),
             "--namespace", ns], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        stats_file = tmp / "run" / "learner_stats.json"
        try:
            _wait(stats_file.exists, 60)
            actors = [subprocess.Popen(
                [sys.executable, "-m", "bench.synthetic_actor", "--id", str(i), "--connect",
                 endpoint, "--namespace", ns, "--seconds", str(seconds)],
                stdout=subprocess.PIPE, text=True) for i in range(ACTORS)]
            outs = [a.communicate(timeout=seconds + 60)[0] for a in actors]
            sent = sum(json.loads(o.strip().splitlines()[-1])["transitions_sent"] for o in outs)
            try:
                stats = _wait(lambda: _accounted(stats_file, sent), 60)
            except TimeoutError:
                raise AssertionError(f"unaccounted transitions: sent {sent}, learner "
                                     f"{json.loads(stats_file.read_text())}") from None
        finally:
            stop_processes([learner])
    if stats["transitions_lost"] or stats["transitions_dropped"]:
        raise AssertionError(f"ingest lost transitions: {stats}")
    rate = stats["transitions_received"] / seconds
    return {"value": round(rate, 1), "unit": "transitions/s ingested, 0 lost",
            "reference": TARGET, "ratio": round(rate / TARGET, 3)}


def _accounted(stats_file: Path, sent: int) -> dict | None:
    try:
        s = json.loads(stats_file.read_text())
    except (OSError, ValueError):
        return None
    # sent = received + lost (dropped ones are among the received)
    return s if s["transitions_received"] + s["transitions_lost"] == sent else None


def _wait(condition, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(0.2)
    raise TimeoutError(f"benchmark condition not reached: {condition}")
