"""Bounded waits and what tests poll: unique namespaces, run directories' JSON files."""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable
from pathlib import Path


def unique_namespace(prefix: str = "t") -> str:
    return f"{prefix}{uuid.uuid4().hex[:10]}"


def wait_for(condition: Callable[[], object], timeout: float, what: str,
             period: float = 0.1) -> object:
    """Poll `condition` until it returns something truthy; fail the test after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def stats_of(run_dir: Path) -> dict | None:
    """The learner's `learner_stats.json` in `run_dir`, or None while there is none."""
    return read_json(run_dir / "learner_stats.json")


def long_run_config(tmp_path: Path, **overrides: object) -> Path:
    """A TOML config over the smoke preset that trains until the test stops it. It
    checkpoints every 30 flights, not the preset's 3: each save writes the replay (16 MB),
    and with one every 3 short flights a 2-core machine's learner spent its ingest thread
    saving, fell behind, and once lost an actor's batch. It keeps the latest two checkpoints
    only, so a test's disk stays small however long it runs."""
    fields = {"flights": 1_000_000, "checkpoint_every": 30, "keep_checkpoints": 2,
              **overrides}
    path = tmp_path / "long.toml"
    path.write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in fields.items()))
    return path
