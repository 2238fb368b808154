"""Both `Transport`s: the in-memory one (common/transport.py) and Zenoh on loopback
(common/zenoh_transport.py), with the same expectations (SPEC §3)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator

import pytest
import zenoh
from conftest import wait_for
from hypothesis import given, settings
from hypothesis import strategies as st

from common import keys
from common.transport import InMemoryBus, InMemoryTransport, check_key_expr, key_matches
from common.zenoh_transport import ZenohTransport, make_zenoh_config

WAIT = 10.0  # generous bound for any cross-session event on loopback


# --- key expressions

@pytest.mark.parametrize("expr, key, match", [
    ("a/b", "a/b", True), ("a/b", "a/bc", False), ("a/b", "a/b/c", False),
    ("a/*", "a/b", True), ("a/*", "a/b/c", False), ("a/*", "a", False), ("*/b", "a/b", True),
    ("a/**", "a", True), ("a/**", "a/b/c", True), ("**", "x/y", True), ("a/**/c", "a/c", True),
    ("a/**/c", "a/b/x/c", True), ("a/**/c", "a/b/x", False), ("a/*/c/**", "a/x/c", True),
    ("q/transitions/*", "q/transitions/3", True), ("q/transitions/*", "r/transitions/3", False),
])
def test_key_matches(expr, key, match):
    assert key_matches(expr, key) is match
    assert zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)) is match  # the reference


@pytest.mark.parametrize("expr", ["", "a//b", "/a", "a/", "a/b*", "a/$*", "a/#", "a/?x",
                                  "a/**/**", "**/*"])
def test_invalid_key_exprs_rejected(expr):
    with pytest.raises(ValueError):
        check_key_expr(expr)
    with pytest.raises(zenoh.ZError):
        zenoh.KeyExpr(expr)


def test_wildcard_key_is_not_a_concrete_key():
    with pytest.raises(ValueError):
        key_matches("a/*", "a/*")


@settings(max_examples=300, deadline=None)
@given(expr=st.lists(st.sampled_from(["a", "b", "*", "**"]), min_size=1, max_size=4),
       key=st.lists(st.sampled_from(["a", "b"]), min_size=1, max_size=4))
def test_key_matches_agrees_with_zenoh(expr, key):
    expr_s, key_s = "/".join(expr), "/".join(key)
    try:
        zexpr = zenoh.KeyExpr(expr_s)
    except zenoh.ZError:
        with pytest.raises(ValueError):
            check_key_expr(expr_s)
        return
    assert key_matches(expr_s, key_s) is zexpr.includes(zenoh.KeyExpr(key_s))


# --- in-memory transport

@pytest.fixture
def bus() -> Iterator[InMemoryBus]:
    yield InMemoryBus()


def test_in_memory_pub_sub_with_wildcards_and_namespaces(bus):
    learner, actor, other = InMemoryTransport(bus), InMemoryTransport(bus), InMemoryTransport(bus)
    got, got_other = [], []
    learner.subscribe(keys.all_transitions("q"), lambda k, p: got.append((k, p)))
    other.subscribe(keys.all_transitions("r"), lambda k, p: got_other.append((k, p)))
    actor.publish(keys.transitions("q", 3), b"x")
    actor.publish(keys.episodes("q", 3), b"not a transition")
    actor.publish(keys.transitions("r", 1), b"y")
    assert got == [("q/transitions/3", b"x")]
    assert got_other == [("r/transitions/1", b"y")]  # two clusters do not see each other


def test_in_memory_handler_errors_never_reach_the_publisher(bus, caplog):
    a, b = InMemoryTransport(bus), InMemoryTransport(bus)
    got = []

    def bad(key: str, payload: bytes) -> None:
        raise RuntimeError("receiver bug")

    a.subscribe("t/**", bad)
    a.subscribe("t/**", lambda k, p: got.append(p))
    b.publish("t/x", b"1")
    assert got == [b"1"] and "receiver bug" in caplog.text


def test_in_memory_handler_may_publish_and_unsubscribe(bus):
    t = InMemoryTransport(bus)
    got = []
    sub = None

    def echo(key: str, payload: bytes) -> None:
        got.append(payload)
        if key == "a/ping":
            t.publish("a/pong", payload)
            sub.close()

    sub = t.subscribe("a/*", echo)
    t.publish("a/ping", b"1")
    t.publish("a/ping", b"2")  # unsubscribed by the first delivery
    assert got == [b"1", b"1"]


def test_in_memory_query(bus):
    learner, actor = InMemoryTransport(bus), InMemoryTransport(bus)
    assert actor.query(keys.weights_latest("q"), 1.0) is None  # nobody serves yet
    state = {"w": None}
    learner.serve(keys.weights_latest("q"), lambda: state["w"])
    assert actor.query(keys.weights_latest("q"), 1.0) is None  # nothing to serve yet
    state["w"] = b"v1"
    assert actor.query(keys.weights_latest("q"), 1.0) == b"v1"
    learner.serve("z/bad", lambda: 1 / 0)
    assert actor.query("z/bad", 1.0) is None


def test_in_memory_liveliness(bus):
    learner, actor1, actor2 = (InMemoryTransport(bus) for _ in range(3))
    actor1.declare_token(keys.alive_actor("q", 1))
    joins, leaves = [], []
    learner.watch_tokens(keys.all_alive_actors("q"), joins.append, leaves.append)
    assert joins == ["q/alive/actor/1"]  # already alive: reported at watch time
    token = actor2.declare_token(keys.alive_actor("q", 2))
    actor2.declare_token(keys.alive_learner("q"))  # not an actor token
    assert joins == ["q/alive/actor/1", "q/alive/actor/2"]
    token.close()
    token.close()  # idempotent
    assert leaves == ["q/alive/actor/2"]
    actor1.close()  # a transport's close takes its tokens with it
    assert leaves == ["q/alive/actor/2", "q/alive/actor/1"]
    assert bus.alive() == {"q/alive/learner"}


def test_in_memory_close_removes_everything(bus):
    a, b = InMemoryTransport(bus), InMemoryTransport(bus)
    got = []
    a.subscribe("x/**", lambda k, p: got.append(p))
    a.serve("x/q", lambda: b"r")
    a.declare_token("x/alive")
    a.close()
    a.close()
    b.publish("x/y", b"1")
    assert got == [] and b.query("x/q", 1.0) is None and bus.alive() == set()
    with pytest.raises(RuntimeError):
        a.publish("x/y", b"1")
    with pytest.raises(RuntimeError):
        a.subscribe("x/**", lambda k, p: None)


def test_in_memory_concurrent_publishers(bus):
    sub, count, lock = InMemoryTransport(bus), [0], threading.Lock()

    def on_message(key: str, payload: bytes) -> None:
        with lock:
            count[0] += 1

    sub.subscribe("c/*", on_message)
    pubs = [InMemoryTransport(bus) for _ in range(4)]
    threads = [threading.Thread(target=lambda p=p, i=i: [p.publish(f"c/{i}", b"m")
                                                         for _ in range(500)])
               for i, p in enumerate(pubs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=WAIT)
    assert count[0] == 2000


def test_in_memory_rejects_bad_input(bus):
    t = InMemoryTransport(bus)
    with pytest.raises(TypeError):
        t.publish("a/b", memoryview(b"x"))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        t.publish("a/*", b"x")
    with pytest.raises(ValueError):
        t.subscribe("a//b", lambda k, p: None)


# --- Zenoh on loopback

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def test_zenoh_1000_messages_arrive_complete_and_in_order(pair, ns):
    listener, connector = pair
    got: list[bytes] = []
    listener.subscribe(f"{ns}/**", lambda k, p: got.append(p) if k == f"{ns}/data" else None)
    probes: list[bytes] = []
    listener.subscribe(f"{ns}/probe", lambda k, p: probes.append(p))
    probe_until_delivered(connector, f"{ns}/probe", probes)
    payload = os.urandom(6_000)
    for i in range(1000):
        connector.publish(f"{ns}/data", i.to_bytes(4, "little") + payload)
    wait_for(lambda: len(got) >= 1000, WAIT, "1000 messages")
    assert [int.from_bytes(p[:4], "little") for p in got] == list(range(1000))
    assert all(p[4:] == payload for p in got)


def test_zenoh_4mb_payload(pair, ns):
    listener, connector = pair
    got: list[bytes] = []
    listener.subscribe(f"{ns}/big", lambda k, p: got.append(p))
    probe_until_delivered(connector, f"{ns}/big", got)
    big = os.urandom(4 << 20)
    connector.publish(f"{ns}/big", big)
    wait_for(lambda: len(got) >= 2 and got[-1] != b"probe", WAIT, "the 4 MB message")
    assert got[-1] == big


def _raw_subscriber(t: ZenohTransport, key: str, got: list) -> None:
    """A plain Zenoh subscriber that keeps each payload (so its buffer stays in use) and
    whether it arrived in shared memory."""
    t.session.declare_subscriber(
        key, lambda s: got.append((s.payload, s.payload.as_shm() is not None)))


def test_zenoh_large_payloads_are_put_from_shared_memory(pair, ns):
    """Payloads >= 1 MiB travel as one shared-memory buffer (not copied per subscriber); a
    full pool (subscribers still holding every buffer) falls back to plain puts, never
    blocking or losing a message."""
    from common.zenoh_transport import SHM_MIN_BYTES, SHM_POOL_BYTES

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


def test_zenoh_query(pair, ns):
    listener, connector = pair
    weights = os.urandom(3_700_000)  # the size of the QNetwork's weights
    listener.serve(keys.weights_latest(ns), lambda: weights)
    listener.serve(f"{ns}/nothing", lambda: None)
    replies: list[bytes | None] = []
    wait_for(lambda: replies.append(connector.query(keys.weights_latest(ns), 2.0)) or replies[-1],
             WAIT, "a reply from the queryable")
    assert replies[-1] == weights
    t0 = time.monotonic()
    assert connector.query(f"{ns}/nothing", 5.0) is None
    assert connector.query(f"{ns}/nobody", 5.0) is None
    assert time.monotonic() - t0 < 4.0  # "nothing" and "nobody" answer at once, no timeout


def test_zenoh_liveliness_join_and_leave(endpoint, opened, ns):
    learner = ZenohTransport.open(make_zenoh_config(listen=[endpoint]))
    opened.append(learner)
    early = ZenohTransport.open(make_zenoh_config(connect=[endpoint]))
    opened.append(early)
    early.declare_token(keys.alive_actor(ns, 1))
    wait_for(lambda: learner.session.info.peers_zid(), WAIT, "the peers to connect")
    joins: list[str] = []
    leaves: list[str] = []
    learner.watch_tokens(keys.all_alive_actors(ns), joins.append, leaves.append)
    wait_for(lambda: joins == [keys.alive_actor(ns, 1)], WAIT, "the already-alive token")
    late = ZenohTransport.open(make_zenoh_config(connect=[endpoint]))
    opened.append(late)
    token = late.declare_token(keys.alive_actor(ns, 2))
    wait_for(lambda: keys.alive_actor(ns, 2) in joins, WAIT, "the new token")
    token.close()
    wait_for(lambda: leaves == [keys.alive_actor(ns, 2)], WAIT, "the closed token to leave")
    early.close()  # the whole session goes: its token leaves
    wait_for(lambda: keys.alive_actor(ns, 1) in leaves, WAIT, "the closed session's token")


def test_zenoh_handler_errors_do_not_stop_the_subscription(pair, ns):
    listener, connector = pair
    got: list[bytes] = []

    def flaky(key: str, payload: bytes) -> None:
        got.append(payload)
        raise ValueError("receiver bug")

    listener.subscribe(f"{ns}/x", flaky)
    probe_until_delivered(connector, f"{ns}/x", got)
    connector.publish(f"{ns}/x", b"after")
    wait_for(lambda: b"after" in got, WAIT, "a message after the handler raised")


def test_zenoh_actor_before_learner_and_learner_restart(endpoint, opened, ns):
    """The connector opens with nobody listening, then reaches each new listener by itself."""
    actor = ZenohTransport.open(make_zenoh_config(connect=[endpoint]))
    opened.append(actor)
    for generation in range(2):
        learner = ZenohTransport.open(make_zenoh_config(listen=[endpoint]))
        got: list[bytes] = []
        try:
            learner.subscribe(keys.all_transitions(ns), lambda k, p, got=got: got.append(p))
            probe_until_delivered(actor, keys.transitions(ns, 0), got)
        finally:
            learner.close()
        assert got, generation


def test_zenoh_close_is_idempotent_and_final(pair, ns):
    listener, connector = pair
    sub = connector.subscribe(f"{ns}/x", lambda k, p: None)
    connector.declare_token(f"{ns}/alive")
    connector.close()
    connector.close()
    sub.close()  # after the session: a no-op
    with pytest.raises(RuntimeError):
        connector.publish(f"{ns}/x", b"1")
    with pytest.raises(TypeError):
        listener.publish(f"{ns}/x", memoryview(b"1"))  # type: ignore[arg-type]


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
        "from common.zenoh_transport import ZenohTransport, make_zenoh_config\n"
        f"t = ZenohTransport.open(make_zenoh_config(listen=['{endpoint}']))\n"
        "t.subscribe('x/**', lambda k, p: None)\n"
        "t.serve('x/q', lambda: None)\n"
        "t.watch_tokens('x/**', print, print)\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-c", script], cwd=root, timeout=30,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
