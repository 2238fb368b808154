"""Commands run as separate OS processes, each one stopped by its pid when the test ends."""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from common.runtime import stop_processes

BIN = Path(sys.executable).parent
"""Where the project's commands (`learner`, `actor`, `evaluator`, `quadnav`) are installed."""


def processes_mentioning(text: str) -> list[int]:
    """Pids of live processes whose command line contains `text` (this test's run dir)."""
    return [pid for pid in _pids() if pid != os.getpid() and text in command_line(pid)]


def command_line(pid: int) -> str:
    """The process's arguments joined by spaces ("" once it has gone)."""
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def niceness(pid: int) -> int | None:
    """The process's nice value (None once it has gone)."""
    stat = _stat(pid)
    return None if stat is None else int(stat[16])


def niceness_in_group(pgid: int) -> dict[int, int]:
    """pid -> nice value of each live process in the process group `pgid`."""
    found = {}
    for pid in _pids():
        stat = _stat(pid)
        if stat is not None and int(stat[2]) == pgid:
            found[pid] = int(stat[16])
    return found


def signal_another_thread(pid: int, sig: int = signal.SIGTERM) -> int:
    """Send `sig` to one of the process's threads other than its main one, as the kernel
    may do with a signal sent to the process (`kill`); the thread's id."""
    others = sorted(int(t.name) for t in (Path("/proc") / str(pid) / "task").iterdir()
                    if int(t.name) != pid)
    assert others, f"process {pid} has no thread besides its main one"
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.tgkill(pid, others[-1], sig) != 0:
        raise OSError(ctypes.get_errno(), f"tgkill({pid}, {others[-1]})")
    return others[-1]


def _pids() -> list[int]:
    return [int(entry.name) for entry in Path("/proc").iterdir() if entry.name.isdigit()]


def _stat(pid: int) -> list[str] | None:
    """/proc/PID/stat's fields after "(comm)": state ppid pgrp ... (nice is [16])."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


class Processes:
    """Start commands as separate OS processes; every one is stopped by its pid at teardown."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        exe = BIN / args[0]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        out = open(self.log_dir / f"{name}.out", "w")
        err = open(self.log_dir / f"{name}.err", "w")
        proc = subprocess.Popen([str(exe), *args[1:]], stdout=out, stderr=err, env=env,
                                start_new_session=True)
        proc.name = name  # type: ignore[attr-defined]
        self.procs.append(proc)
        return proc

    def stop(self, proc: subprocess.Popen, sig: int = signal.SIGTERM,
             timeout: float = 30) -> int:
        """Stop `proc` with `sig` (SIGTERM: the way users stop a process) and return its exit
        code; a process that does not stop within `timeout` s is killed, and the test fails."""
        if stop_processes([proc], timeout, sig=sig):
            raise AssertionError(f"{proc.name} did not stop within {timeout} s")
        return proc.returncode

    def output(self, proc: subprocess.Popen, stream: str = "out") -> str:
        return (self.log_dir / f"{proc.name}.{stream}").read_text()

    def kill_all(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(10)


def start_command(processes: Processes, name: str, argv: list[str],
                  env: dict[str, str] | None = None) -> subprocess.Popen:
    """Like `Processes.start`, for any command line (`ip netns exec ...`, `sh -c ...`); the
    process is killed at teardown like the others."""
    out = open(processes.log_dir / f"{name}.out", "w")
    err = open(processes.log_dir / f"{name}.err", "w")
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1",
                "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", **(env or {})}
    proc = subprocess.Popen(argv, stdout=out, stderr=err, env=full_env, start_new_session=True)
    proc.name = name  # type: ignore[attr-defined]
    processes.procs.append(proc)
    return proc


def last_json_line(text: str) -> dict:
    """The last line of a process's stdout that is a JSON object (an actor's exit summary)."""
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise AssertionError(f"no JSON line in output: {text[-500:]!r}")
