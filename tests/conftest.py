"""Fixtures only; the helpers they use live in `tests/support/`.

Tests are grouped by tier: `unit/` (maths, wire, buffer, env pieces, transports; no process
is started), `inprocess/` (a whole cluster in one process over the in-memory transport),
`cluster/` (real processes over Zenoh on loopback, and the commands as users run them) and
`namespaces/` (processes in Linux network namespaces as separate machines; root only).
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from support.netns import Hosts, netns_capable
from support.procs import Processes


@pytest.fixture(autouse=True)
def _signal_handlers():
    """Put back SIGINT's and SIGTERM's handlers after each test: a role's `main` run in this
    process (the evaluator's, in-process tests) installs `cli.stop_on_signals`, which would
    otherwise turn every later Ctrl-C into a stop event nobody waits on, and pytest could not
    be interrupted for the rest of the session."""
    from common import cli

    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)
    cli._stop_event = None


@pytest.fixture
def processes(tmp_path):
    """`Processes` whose every process is killed at teardown, its output shown on failure."""
    logs = tmp_path / "logs"
    logs.mkdir()
    group = Processes(logs)
    try:
        yield group
    finally:
        group.kill_all()
        for proc in group.procs:  # show what the processes said when a test failed
            for stream in ("out", "err"):
                text = (logs / f"{proc.name}.{stream}").read_text()[-3000:]
                if text.strip():
                    print(f"----- {proc.name} std{stream} (tail) -----\n{text}")


@pytest.fixture
def hosts():
    """`Hosts`, deleted at teardown (request it before `processes`, so that the processes are
    killed first)."""
    reason = netns_capable()
    if reason:
        pytest.skip(reason)
    group = Hosts()
    try:
        yield group
    finally:
        group.close()


@pytest.fixture(scope="session")
def smoke_run_dir(tmp_path_factory) -> Path:
    """A real run directory from one in-process smoke training (~3 s, once per session):
    `checkpoints/flights-000003.pt`, `flights-000006.pt`, ... Read-only: copy what you change."""
    from common.config import load_config
    from deploy.inprocess import run_in_process

    run_dir = tmp_path_factory.mktemp("smoke-run")
    run = run_in_process(load_config("smoke"), run_dir, actors=1, namespace="smoke",
                         timeout=120)
    assert run.finished, "the smoke training did not finish in time"
    return run_dir
