"""A secured cluster's files for the tests, made by `python -m deploy.secure` as users make
them (docs/deployment.md, "Secured"), and the Zenoh configs it wrote, read and varied."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run_secure(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """`python -m deploy.secure ARGS` from the repository root; skips without openssl."""
    if not shutil.which("openssl"):
        pytest.skip("openssl is not installed (Debian: apt-get install openssl)")
    return subprocess.run([sys.executable, "-m", "deploy.secure", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def make_secured(directory: Path, actors: int, namespace: str, *,
                 hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
                 extra: tuple[str, ...] = ("--in-place",)) -> Path:
    """The script's output for `actors` actors in `directory` (by default with the configs
    naming the files where they are, the learner's certificate valid for this machine).
    Returns `directory`."""
    done = run_secure("--actors", str(actors), "--out", str(directory), "--namespace",
                      namespace, "--hosts", ",".join(hosts), *extra)
    assert done.returncode == 0, f"deploy.secure failed:\n{done.stderr}"
    return directory


def read_config(path: Path) -> dict:
    """A JSON5 config the script wrote: `//` comment lines, then JSON."""
    return json.loads(re.sub(r"(?m)^\s*//.*$", "", path.read_text()))


def write_config(path: Path, config: dict) -> Path:
    path.write_text(json.dumps(config, indent=2))
    return path


def passwords(secured: Path) -> dict[str, str]:
    """user → password, from the learner's users.txt."""
    lines = (secured / "learner" / "users.txt").read_text().splitlines()
    return dict(line.split(":", 1) for line in lines if line)
