"""Shared test helpers: free ports, processes that are always stopped, bounded waits."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def split_weights(data: bytes) -> tuple[dict, list[bytes]]:
    """A weights message's header map and each tensor's data, read as common/wire.py's
    docstring says (msgpack header, zero padding to a multiple of 16, the data in order)."""
    import math

    import msgpack

    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(data)
    head = unpacker.unpack()
    offset = unpacker.tell()
    offset += -offset % 16
    datas = []
    for t in head["tensors"]:
        size = 4 * math.prod(t["shape"])
        datas.append(data[offset:offset + size])
        offset += size
    assert offset == len(data)
    return head, datas


def join_weights(head: dict, datas: list[bytes], *, fix_checksum: bool = False) -> bytes:
    """The weights message of `head` and `datas` (what `split_weights` took apart), its
    checksum recomputed when asked (a consistent message with a bad value in it)."""
    from common import wire

    if fix_checksum:
        head = {**head, "checksum": wire._checksum(
            [(t["name"], tuple(t["shape"]), d) for t, d in zip(head["tensors"], datas,
                                                               strict=True)])}
    return wire.frame_weights(head, datas)


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def stats_of(run_dir: Path) -> dict | None:
    """The learner's `learner_stats.json` in `run_dir`, or None while there is none."""
    return read_json(run_dir / "learner_stats.json")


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
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
            raise AssertionError(f"{proc.name} did not stop within {timeout} s") from None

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


@pytest.fixture
def processes(tmp_path):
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


# --- helpers for the deployment and fault tests (tests/test_deploy.py, test_faults.py,
# test_security.py) ------------------------------------------------------------------------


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


def long_run_config(tmp_path: Path, **overrides: object) -> Path:
    """A TOML config over the smoke preset that trains until the test stops it."""
    fields = {"flights": 1_000_000, **overrides}
    path = tmp_path / "long.toml"
    path.write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in fields.items()))
    return path


def _run_root(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(argv, check=True, capture_output=True, text=True, timeout=30)


def netns_capable() -> str | None:
    """None if this machine can make network namespaces and veth pairs, else why not."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if not shutil.which("ip"):
        return "the `ip` command (iproute2) is not installed"
    name = f"qnprobe{uuid.uuid4().hex[:6]}"
    try:
        _run_root("ip", "netns", "add", name)
        _run_root("ip", "netns", "del", name)
    except (subprocess.CalledProcessError, OSError) as e:
        return f"`ip netns add` does not work here: {e}"
    return None


class Hosts:
    """Network namespaces as separate machines: a `hub` (the learner's host) joined to each
    other host by its own veth pair on its own /24 (10.77.<k>.0/24: hub .1, host .2)."""

    def __init__(self) -> None:
        self.tag = uuid.uuid4().hex[:6]
        self.namespaces: list[str] = []
        self.links: dict[str, tuple[str, str, str]] = {}  # host -> (hub dev, hub ip, host ip)
        self.hub = self._add_namespace("hub")

    def _add_namespace(self, role: str) -> str:
        ns = f"qn{self.tag}{role}"
        _run_root("ip", "netns", "add", ns)
        self.namespaces.append(ns)
        _run_root("ip", "-n", ns, "link", "set", "lo", "up")
        return ns

    def add_host(self, role: str) -> str:
        """A new namespace linked to the hub; returns its name."""
        ns = self._add_namespace(role)
        k = len(self.links) + 1
        hub_dev, host_dev = f"h{self.tag}{k}", f"v{self.tag}{k}"
        _run_root("ip", "link", "add", hub_dev, "netns", self.hub, "type", "veth",
                  "peer", "name", host_dev, "netns", ns)
        hub_ip, host_ip = f"10.77.{k}.1", f"10.77.{k}.2"
        _run_root("ip", "-n", self.hub, "addr", "add", f"{hub_ip}/24", "dev", hub_dev)
        _run_root("ip", "-n", ns, "addr", "add", f"{host_ip}/24", "dev", host_dev)
        _run_root("ip", "-n", self.hub, "link", "set", hub_dev, "up")
        _run_root("ip", "-n", ns, "link", "set", host_dev, "up")
        self.links[ns] = (hub_dev, hub_ip, host_ip)
        return ns

    def hub_address(self, host: str) -> str:
        """The hub's (learner's) address as `host` reaches it."""
        return self.links[host][1]

    def set_link(self, host: str, up: bool) -> None:
        """Cut (or restore) the cable between `host` and the hub."""
        _run_root("ip", "-n", self.hub, "link", "set", self.links[host][0],
                  "up" if up else "down")

    def exec_argv(self, ns: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]

    def close(self) -> None:
        for ns in reversed(self.namespaces):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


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


def make_certificates(directory: Path, names: list[str], ca_name: str = "ca") -> Path:
    """A CA (`<ca_name>.pem`/`.key`) and, for each name, `<name>.pem`/`.key` signed by it with
    CN = name and subjectAltNames localhost, 127.0.0.1 and the name (what docs/deployment.md
    tells users to run). Returns `directory`."""
    if not shutil.which("openssl"):
        pytest.skip("openssl is not installed")
    directory.mkdir(parents=True, exist_ok=True)

    def ssl(*argv: str) -> None:
        subprocess.run(["openssl", *argv], check=True, capture_output=True, timeout=60,
                       cwd=directory)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "30", "-subj",
        f"/CN=quadnav-{ca_name}", "-keyout", f"{ca_name}.key", "-out", f"{ca_name}.pem",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for name in names:
        (directory / f"{name}.ext").write_text(
            f"subjectAltName=DNS:localhost,DNS:{name},IP:127.0.0.1\n"
            "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
            "extendedKeyUsage=serverAuth,clientAuth\n")
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={name}",
            "-keyout", f"{name}.key", "-out", f"{name}.csr")
        ssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca_name}.pem", "-CAkey",
            f"{ca_name}.key", "-CAcreateserial", "-days", "30", "-out", f"{name}.pem",
            "-extfile", f"{name}.ext")
    return directory


@pytest.fixture(scope="session")
def smoke_run_dir(tmp_path_factory) -> Path:
    """A real run directory from one in-process smoke training (~3 s, once per session):
    `checkpoints/flights-000003.pt`, `flights-000006.pt`, ... Read-only: copy what you change."""
    import threading

    from actors.actor import Actor
    from common.config import load_config
    from common.transport import InMemoryBus, InMemoryTransport
    from learner.service import Learner

    run_dir = tmp_path_factory.mktemp("smoke-run")
    cfg = load_config("smoke")
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), run_dir, namespace="smoke")
    actor = Actor(cfg, InMemoryTransport(bus), 0, namespace="smoke")
    stop, learner_stop = threading.Event(), threading.Event()

    def fly() -> None:
        actor.start()
        if actor.wait_for_weights(stop):
            actor.run(stop)

    thread = threading.Thread(target=fly, daemon=True)
    timer = threading.Timer(120, learner_stop.set)  # a bound, not a sleep
    learner.start()
    thread.start()
    timer.start()
    try:
        learner.run(learner_stop)
    finally:
        timer.cancel()
        stop.set()
        thread.join(timeout=30)
        learner.close()
        actor.close()
    assert learner.finished, "the smoke training did not finish in time"
    return run_dir
