"""What only the Zenoh transport does: its config, large payloads and shared memory,
reconnection, clean exits."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from support.waits import wait_for

from common.protocol import routes
from common.runtime import free_port
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

WAIT = 10.0  # generous bound for any cross-session event on loopback


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def ns() -> str:
    return f"test-{uuid.uuid4().hex[:12]}"


@pytest.fixture
def opened() -> Iterator[list[ZenohTransport]]:
    """Every transport a test opens goes here, and is closed even when the test fails."""
    transports: list[ZenohTransport] = []
    yield transports
    for t in transports:
        t.close()


@pytest.fixture
def pair(endpoint, opened) -> tuple[ZenohTransport, ZenohTransport]:
    """(listener, connector) sessions, connected to each other."""
    listener = ZenohTransport.open(make_zenoh_config(listen=[endpoint]))
    opened.append(listener)
    connector = ZenohTransport.open(make_zenoh_config(connect=[endpoint]))
    opened.append(connector)
    wait_for(lambda: listener.session.info.peers_zid(), WAIT, "the peers to connect")
    return listener, connector


def probe_until_delivered(pub: ZenohTransport, key: str, got: list) -> None:
    """Publish on `key` until the subscription has propagated and a probe arrived."""
    def delivered() -> bool:
        pub.publish(key, b"probe")
        return bool(got)

    wait_for(delivered, WAIT, f"the subscription on {key} to propagate")


def _raw_subscriber(t: ZenohTransport, key: str, got: list) -> None:
    """A plain Zenoh subscriber that keeps each payload (so its buffer stays in use) and
    whether it arrived in shared memory."""
    t.session.declare_subscriber(
        key, lambda s: got.append((s.payload, s.payload.as_shm() is not None)))


def test_zenoh_config_settings(tmp_path):
    config = make_zenoh_config(connect=["tcp/10.0.0.1:7447"])
    assert config.get_json("mode") == '"peer"'
    assert config.get_json("listen/endpoints") == "[]"
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("connect/timeout_ms") == "-1"
    assert config.get_json("connect/exit_on_failure") == "false"
    path = tmp_path / "client.json5"
    path.write_text("{ mode: 'client', connect: { endpoints: ['tcp/10.0.0.2:7447'] } }")
    config = make_zenoh_config(config_file=path)
    assert config.get_json("mode") == '"client"'
    assert config.get_json("connect/endpoints") == '["tcp/10.0.0.2:7447"]'
    assert config.get_json("scouting/multicast/enabled") == "false"
    config = make_zenoh_config(config_file=path, connect=["tcp/10.0.0.3:7447"])
    assert config.get_json("connect/endpoints") == '["tcp/10.0.0.3:7447"]'  # explicit wins
    (tmp_path / "bad.json5").write_text("{ mode: 'client', ")
    for bad in (tmp_path / "bad.json5", tmp_path / "missing.json5"):
        with pytest.raises(ValueError, match=str(bad)):
            make_zenoh_config(config_file=bad)
    with pytest.raises(ValueError):
        make_zenoh_config(mode="broker")


def test_zenoh_4mb_payload(pair, ns):
    listener, connector = pair
    got: list[bytes] = []
    listener.subscribe(f"{ns}/big", lambda k, p: got.append(p))
    probe_until_delivered(connector, f"{ns}/big", got)
    big = os.urandom(4 << 20)
    connector.publish(f"{ns}/big", big)
    wait_for(lambda: len(got) >= 2 and got[-1] != b"probe", WAIT, "the 4 MB message")
    assert got[-1] == big


def test_zenoh_large_payloads_are_put_from_shared_memory(pair, ns):
    """Payloads >= 1 MiB travel as one shared-memory buffer (not copied per subscriber); a
    full pool (subscribers still holding every buffer) falls back to plain puts, never
    blocking or losing a message."""
    from common.transport.zenoh_transport import SHM_MIN_BYTES, SHM_POOL_BYTES

    listener, connector = pair
    got: list = []
    _raw_subscriber(listener, f"{ns}/big", got)
    probe_until_delivered(connector, f"{ns}/big", got)
    size = 2 * SHM_MIN_BYTES
    payloads = [bytes([i]) * size for i in range(SHM_POOL_BYTES // size + 4)]  # > the pool
    for p in payloads:
        connector.publish(f"{ns}/big", p)

    def large() -> list:
        return [(z, shm) for z, shm in got if len(z.to_bytes()) == size]

    wait_for(lambda: len(large()) >= len(payloads), WAIT, "the large messages")
    assert [z.to_bytes() for z, _ in large()] == payloads
    assert all(shm for _, shm in large()[:4])  # the first ones: the pool had room


def test_zenoh_large_payloads_without_shared_memory(endpoint, opened, ns):
    off = make_zenoh_config(listen=[endpoint])
    off.insert_json5("transport/shared_memory/enabled", "false")
    listener = ZenohTransport.open(off)
    opened.append(listener)
    connector = ZenohTransport.open(make_zenoh_config(connect=[endpoint]))
    opened.append(connector)
    got: list = []
    _raw_subscriber(connector, f"{ns}/big", got)
    probe_until_delivered(listener, f"{ns}/big", got)
    big = os.urandom(3 << 20)
    listener.publish(f"{ns}/big", big)
    wait_for(lambda: len(got) >= 2 and got[-1][0].to_bytes() != b"probe", WAIT, "the message")
    assert got[-1][0].to_bytes() == big and not got[-1][1]  # over TCP, not shared memory


def test_zenoh_actor_before_learner_and_learner_restart(endpoint, opened, ns):
    """The connector opens with nobody listening, then reaches each new listener by itself."""
    actor = ZenohTransport.open(make_zenoh_config(connect=[endpoint]))
    opened.append(actor)
    for generation in range(2):
        learner = ZenohTransport.open(make_zenoh_config(listen=[endpoint]))
        got: list[bytes] = []
        try:
            learner.subscribe(routes.TRANSITIONS.pattern(ns), lambda k, p, got=got: got.append(p))
            probe_until_delivered(actor, routes.TRANSITIONS.key(ns, 0), got)
        finally:
            learner.close()
        assert got, generation


def test_zenoh_listen_port_in_use_is_a_clear_error(pair, endpoint):
    with pytest.raises(ConnectionError, match="cannot open Zenoh session"):
        ZenohTransport.open(make_zenoh_config(listen=[endpoint]))


def test_zenoh_client_gives_up_only_when_told(endpoint):
    t0 = time.monotonic()
    with pytest.raises(ConnectionError):
        ZenohTransport.open(make_zenoh_config(connect=[endpoint], mode="client"), timeout=0.5)
    assert time.monotonic() - t0 < WAIT


def test_zenoh_session_left_open_does_not_hang_the_interpreter(endpoint):
    script = (
        "from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config\n"
        f"t = ZenohTransport.open(make_zenoh_config(listen=['{endpoint}']))\n"
        "t.subscribe('x/**', lambda k, p: None)\n"
        "t.serve('x/q', lambda request: None)\n"
        "t.watch_tokens('x/**', print, print)\n"
    )
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-c", script], cwd=root, timeout=30,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
