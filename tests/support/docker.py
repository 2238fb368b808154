"""A Docker engine for the tests, and a docker-compose project in it.

`docker_engine()` uses the engine that answers at `DOCKER_HOST` (or the default socket) if
there is one; else it starts its own `dockerd` (root only): its own socket, exec root and data
root, no iptables and no default bridge (compose's own networks still join the containers),
and stops it by its pid at the end, however the tests end. The data root is a cache
(`QUADNAV_DOCKER_ROOT`, default `~/.cache/quadnav/docker`), so the base image and the image's
dependency layer are built once per machine; a second test session at the same time gets a
temporary one. Where no engine can be had, the tests skip with the reason, unless
`QUADNAV_REQUIRE_DOCKER=1` (CI) makes that a failure.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import shutil
import signal
import subprocess
import tarfile
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, NoReturn

import pytest

from support.waits import wait_for

START_TIMEOUT_S = 90
"""How long a started dockerd may take to answer."""

STOP_TIMEOUT_S = 60
"""How long dockerd may take to stop on SIGTERM (it stops its containers first)."""


def unavailable(reason: str) -> NoReturn:
    """Skip the test for `reason`, or fail it where Docker is required (CI)."""
    if os.environ.get("QUADNAV_REQUIRE_DOCKER") == "1":
        pytest.fail(f"Docker is required here (QUADNAV_REQUIRE_DOCKER=1): {reason}")
    pytest.skip(reason)


class Engine:
    """A Docker engine reached at `host` (a `DOCKER_HOST` value); `own` if these tests
    started it."""

    def __init__(self, host: str, own: bool) -> None:
        self.host, self.own = host, own

    @property
    def env(self) -> dict[str, str]:
        """The environment for `docker`, `docker-compose` and deploy/build-image.sh."""
        return {**os.environ, "DOCKER_HOST": self.host}

    def docker(self, *args: str, timeout: float = 120, check: bool = True,
               input: str | None = None) -> subprocess.CompletedProcess[str]:
        """`docker ARGS...`; a failure (with `check`) fails the test with docker's stderr."""
        done = subprocess.run(["docker", *args], capture_output=True, text=True,
                              timeout=timeout, env=self.env, input=input)
        if check and done.returncode != 0:
            raise AssertionError(f"docker {' '.join(args)} exited {done.returncode}:\n"
                                 f"{done.stderr[-3000:]}")
        return done

    def answers(self) -> bool:
        try:
            return self.docker("version", "--format", "{{.Server.Version}}", timeout=20,
                               check=False).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            return False

    def inspect(self, container: str) -> dict:
        """`docker inspect` of one container."""
        return json.loads(self.docker("inspect", container).stdout)[0]

    def read_file(self, container: str, path: str) -> bytes | None:
        """The file `path` in `container` (running or not, volumes included), or None if it
        has none (`docker cp`)."""
        done = subprocess.run(["docker", "cp", f"{container}:{path}", "-"], capture_output=True,
                              timeout=60, env=self.env)
        if done.returncode != 0:
            return None
        with tarfile.open(fileobj=io.BytesIO(done.stdout)) as tar:
            member = tar.next()
            f = tar.extractfile(member) if member is not None else None
            return f.read() if f is not None else None

    def clean(self) -> None:
        """Remove every container, volume and network the engine has (own engines only)."""
        assert self.own, "only an engine these tests started is cleaned wholesale"
        ids = self.docker("ps", "-aq").stdout.split()
        if ids:
            self.docker("rm", "-f", "-v", *ids, timeout=180)
        self.docker("volume", "prune", "-f")
        self.docker("network", "prune", "-f")


def _default_host() -> str:
    return os.environ.get("DOCKER_HOST") or "unix:///var/run/docker.sock"


@contextlib.contextmanager
def _data_root() -> Iterator[tuple[Path, bool]]:
    """The cached data root, locked for this session (`fcntl.flock`); a temporary one when
    another session holds it. Yields (path, temporary)."""
    cache = Path(os.environ.get("QUADNAV_DOCKER_ROOT")
                 or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
                 / "quadnav" / "docker")
    cache.mkdir(parents=True, exist_ok=True)
    lock = os.open(cache.parent / f"{cache.name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            temporary = Path(tempfile.mkdtemp(prefix="quadnav-docker-"))
            try:
                yield temporary, True
            finally:
                shutil.rmtree(temporary, ignore_errors=True)
            return
        yield cache, False
    finally:
        os.close(lock)


def _stop(proc: subprocess.Popen, log: IO[str]) -> None:
    """Stop dockerd by its pid: SIGTERM (it stops its containers and containerd), then SIGKILL
    to its process group if it takes longer than `STOP_TIMEOUT_S`."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(30)
    log.close()


@contextlib.contextmanager
def docker_engine() -> Iterator[Engine]:
    """An engine that answers: the running one, or one started here and stopped at the end."""
    if not shutil.which("docker"):
        unavailable("the docker command is not installed (Debian: apt-get install docker.io)")
    running = Engine(_default_host(), own=False)
    if running.answers():
        yield running
        return
    if not shutil.which("dockerd"):
        unavailable(f"no Docker engine answers at {running.host} and dockerd is not installed "
                    "(Debian: apt-get install docker.io)")
    if os.geteuid() != 0:
        unavailable(f"no Docker engine answers at {running.host}, and starting one needs root")
    # Socket and exec root under a short path (a unix socket's path has at most 107 bytes).
    run = Path(tempfile.mkdtemp(prefix="qnd-", dir="/tmp"))
    try:
        with _data_root() as (data, _):
            sock = run / "docker.sock"
            argv = ["dockerd", "--data-root", str(data), "--exec-root", str(run / "exec"),
                    "--pidfile", str(run / "docker.pid"), "-H", f"unix://{sock}",
                    "--iptables=false", "--ip-masq=false", "--bridge=none"]
            if os.environ.get("QUADNAV_DOCKER_STORAGE_DRIVER"):  # default: dockerd's choice
                argv.append(f"--storage-driver={os.environ['QUADNAV_DOCKER_STORAGE_DRIVER']}")
            log_path = run / "dockerd.log"
            log = open(log_path, "w")
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
            engine = Engine(f"unix://{sock}", own=True)
            try:
                deadline = time.monotonic() + START_TIMEOUT_S
                while not engine.answers():
                    if proc.poll() is not None or time.monotonic() > deadline:
                        unavailable(f"dockerd did not start (exit {proc.poll()}): "
                                    f"{log_path.read_text()[-1500:]}")
                    time.sleep(0.2)
                engine.clean()  # what an interrupted session may have left in the cache
                yield engine
            finally:
                try:
                    if proc.poll() is None and engine.answers():
                        engine.clean()
                finally:
                    _stop(proc, log)
    finally:
        _unmount_under(run)  # dockerd leaves exec/netns/default mounted
        shutil.rmtree(run, ignore_errors=True)


def _unmount_under(directory: Path) -> None:
    """Unmount whatever is mounted below `directory`, deepest first."""
    prefix = f"{directory}/"
    with open("/proc/self/mounts") as f:
        points = [line.split()[1] for line in f]
    for point in sorted((p for p in points if p.startswith(prefix)), key=len, reverse=True):
        subprocess.run(["umount", "-l", point], capture_output=True, timeout=30)


class Compose:
    """A docker-compose project of `file` in `engine`, named `project`, with `env` (the
    QUADNAV_* settings) for every command."""

    def __init__(self, engine: Engine, file: Path, project: str, env: dict[str, str],
                 log_dir: Path) -> None:
        self.engine, self.file, self.project, self.log_dir = engine, file, project, log_dir
        self.env = {**{k: v for k, v in engine.env.items() if not k.startswith("QUADNAV_")},
                    **env}

    def argv(self, *args: str) -> list[str]:
        return ["docker-compose", "--ansi", "never", "-f", str(self.file), "-p", self.project,
                *args]

    def run(self, *args: str, timeout: float = 180,
            check: bool = True) -> subprocess.CompletedProcess[str]:
        """`docker-compose ARGS...`; its output goes to the log too."""
        try:
            done = subprocess.run(self.argv(*args), capture_output=True, text=True,
                                  timeout=timeout, env=self.env, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired as e:
            raise AssertionError(f"docker-compose {' '.join(args)} did not return within "
                                 f"{timeout:.0f} s") from e
        with open(self.log_dir / f"compose-{self.project}.log", "a") as log:
            log.write(f"$ docker-compose {' '.join(args)}\n{done.stdout}{done.stderr}\n")
        if check and done.returncode != 0:
            raise AssertionError(f"docker-compose {' '.join(args)} exited {done.returncode}:\n"
                                 f"{done.stderr[-3000:]}")
        return done

    def containers(self, service: str | None = None) -> list[str]:
        """The ids of the project's containers (of `service`), running or not, by their
        replica number."""
        filters = ["--filter", f"label=com.docker.compose.project={self.project}"]
        if service:
            filters += ["--filter", f"label=com.docker.compose.service={service}"]
        out = self.engine.docker("ps", "-a", *filters, "--format",
                                 '{{.ID}} {{.Label "com.docker.compose.container-number"}}')
        rows = [line.split() for line in out.stdout.splitlines() if line.strip()]
        return [cid for cid, _ in sorted(rows, key=lambda r: int(r[1]) if r[1:] else 0)]

    def container(self, service: str) -> str:
        """The id of `service`'s one container."""
        found = self.containers(service)
        assert len(found) == 1, f"{service}: {len(found)} containers"
        return found[0]

    def state(self, container: str) -> dict:
        """`State` of `docker inspect`, and the container's `RestartCount`."""
        info = self.engine.inspect(container)
        return {**info["State"], "RestartCount": info["RestartCount"]}

    def logs(self, container: str) -> str:
        done = self.engine.docker("logs", container, timeout=60)
        return done.stdout + done.stderr

    def read_json(self, container: str, path: str) -> dict | None:
        data = self.engine.read_file(container, path)
        try:
            return json.loads(data) if data is not None else None
        except ValueError:
            return None

    def wait_exited(self, container: str, timeout: float) -> dict:
        """The state of `container` once it has stopped."""
        return wait_for(lambda: (s := self.state(container)) and not s["Running"]
                        and not s["Restarting"] and s, timeout, f"{container} to stop",
                        period=0.5)

    def volumes(self) -> list[str]:
        """The project's volumes."""
        out = self.engine.docker("volume", "ls", "-q", "--filter",
                                 f"label=com.docker.compose.project={self.project}")
        return out.stdout.split()

    def networks(self) -> list[str]:
        """The project's networks."""
        out = self.engine.docker("network", "ls", "-q", "--filter",
                                 f"label=com.docker.compose.project={self.project}")
        return out.stdout.split()

    def dump_logs(self) -> None:
        """Every container's log into the log directory (shown when a test fails)."""
        for cid in self.containers():
            name = self.engine.inspect(cid)["Name"].lstrip("/")
            (self.log_dir / f"{name}.log").write_text(self.logs(cid))

    def down(self) -> None:
        """`down -v`: stop and remove the containers, the network and the volume (their logs
        kept in the log directory first)."""
        if self.containers():
            self.dump_logs()
        self.run("down", "-v", "--remove-orphans", "-t", "30", timeout=300)


def compose_config(*files: Path, env: dict[str, str] | None = None) -> dict:
    """`docker-compose -f ... config` of the files (it validates them; no engine needed),
    parsed by the system Python's PyYAML, which the Debian docker-compose package depends on
    (so the tests need nothing more than docker-compose itself)."""
    if not shutil.which("docker-compose"):
        pytest.skip("docker-compose is not installed (Debian: apt-get install docker-compose)")
    argv = ["docker-compose"] + [a for f in files for a in ("-f", str(f))] + ["config"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60,
                          env={**os.environ, **(env or {})})
    assert done.returncode == 0, f"docker-compose config rejects the files:\n{done.stderr}"
    return parse_yaml(done.stdout)


def parse_yaml(text: str) -> Any:
    """`text` parsed by the PyYAML of docker-compose's own Python (see `compose_config`)."""
    if not shutil.which("docker-compose"):
        pytest.skip("docker-compose is not installed (Debian: apt-get install docker-compose)")
    interpreter = Path(os.path.realpath(shutil.which("docker-compose"))).read_text().split()[0]
    to_json = "import json, sys, yaml; print(json.dumps(yaml.safe_load(sys.stdin)))"
    parsed = subprocess.run([interpreter.removeprefix("#!"), "-c", to_json], input=text,
                            capture_output=True, text=True, timeout=60, check=True)
    return json.loads(parsed.stdout)
