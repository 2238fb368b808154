"""Process plumbing every role needs: atomic files, rate-limited logs, ports, child processes."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO


def atomic_write(path: str | Path, data: bytes | str, *, durable: bool = False) -> Path:
    """Write `data` to `path` so that a reader, or a process killed mid-write, never sees
    half a file (`atomic_file`)."""
    raw = data.encode() if isinstance(data, str) else data
    with atomic_file(path, durable=durable) as f:
        f.write(raw)
    return Path(path)


@contextlib.contextmanager
def atomic_file(path: str | Path, *, durable: bool = False) -> Iterator[BinaryIO]:
    """A file to write `path` through: a temporary file in the same directory, renamed over
    `path` when the block ends without an error (POSIX rename is atomic), removed otherwise.
    `durable` also fsyncs the file and the directory, so that the new file survives a machine
    crash (checkpoints). The file is world-readable (0644), not mkstemp's 0600: an evaluator
    may run as another user."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "wb") as f:
            yield f
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if durable:
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)  # the rename itself survives a crash
        finally:
            os.close(dir_fd)


class RateLimitedLog:
    """Log the first event of each kind at once, then at most one per `period` s, saying how
    many were suppressed in between: a flood of bad messages must not flood the log."""

    def __init__(self, logger: logging.Logger, period: float = 10.0) -> None:
        self.logger, self.period = logger, period
        self._lock = threading.Lock()
        self._state: dict[str, tuple[float, int]] = {}  # what -> (last logged, suppressed)

    def _due(self, what: str) -> str | None:
        now = time.monotonic()
        with self._lock:
            last, suppressed = self._state.get(what, (-float("inf"), 0))
            if now - last < self.period:
                self._state[what] = (last, suppressed + 1)
                return None
            self._state[what] = (now, 0)
        return f" ({suppressed} more since the last report)" if suppressed else ""

    def warning(self, what: str, message: str, *args: object) -> None:
        if (extra := self._due(what)) is not None:
            self.logger.warning(message + "%s", *args, extra)

    def exception(self, what: str) -> None:
        """From an `except` block: the traceback of the first of its kind, then rate-limited."""
        if (extra := self._due(what)) is not None:
            self.logger.exception("%s raised; ignored%s", what, extra)


def reuse_large_buffers() -> None:
    """Have the C allocator serve buffers of up to 32 MiB from the heap and keep up to 64 MiB
    of freed heap, instead of mapping and unmapping every large buffer.

    A weights message is 3.6 MB, made (learner) or received (actors) several times a second.
    glibc maps each allocation above its threshold afresh: a page fault per 4 KiB on first use,
    and unmapping it stalls the other cores (TLB shootdown). Its threshold starts at 128 KiB and
    rises only with what a process happens to have freed before, so whether a process pays
    depends on its import order: `bench weights_latency` measured 1.8 ms more to make a weights
    message, and 2 ms more from publish to the actors running it, in a process that paid. A
    no-op where the C library is not glibc."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's <malloc.h>
    mallopt(m_mmap_threshold, 32 << 20)
    mallopt(m_trim_threshold, 64 << 20)


def python_module(module: str, *args: str) -> list[str]:
    """The command that runs `python -m module args` in this interpreter, importing the
    quadnav this process imports: `-P` keeps the child's working directory off the front of
    its `sys.path`, where another checkout (a `learner/` or `actors/` folder in the directory
    a command is started from) would otherwise shadow this one. `PYTHONPATH` still counts."""
    return [sys.executable, "-P", "-m", module, *args]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_processes(procs: Iterable[subprocess.Popen], timeout: float = 30.0, *,
                   sig: int = signal.SIGTERM) -> list[str]:
    """Send `sig` to every process still running, wait up to `timeout` s for all of them
    together, SIGKILL those still running. Never leaves a process behind; returns the
    `args[0]` of each one that had to be killed."""
    procs = list(procs)
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(sig)
    deadline = time.monotonic() + timeout
    killed = []
    for proc in procs:
        try:
            proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            killed.append(str(proc.args[0] if isinstance(proc.args, list) else proc.args))
    return killed


class DirectoryInUse(Exception):
    """Another live process holds the directory's lock (`lock_directory`)."""

    def __init__(self, directory: Path, holder: str) -> None:
        super().__init__(f"{directory} is in use by {holder}; stop it first, or choose another "
                         "directory")
        self.directory, self.holder = directory, holder


class DirectoryLock:
    """An exclusive `flock` on `DIR/.lock`, which holds the holder's description. The kernel
    releases it when the process dies, however it dies (`kill -9` too): no stale lock."""

    def __init__(self, directory: str | Path, owner: str) -> None:
        import fcntl

        self.path = Path(directory) / ".lock"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise DirectoryInUse(Path(directory), holder) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{owner} (pid {os.getpid()} on {socket.gethostname()})\n".encode(), 0)
        self._fd: int | None = fd

    def close(self) -> None:
        """Release the lock (the file stays: unlinking it would race a new holder)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
