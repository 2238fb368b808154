"""The `Transport` contract (common/contracts.py), one suite run over both transports: the
in-memory bus, and Zenoh sessions connected on loopback."""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable, Iterator

import pytest
from support.waits import wait_for

from common.contracts import Transport
from common.protocol import routes
from common.runtime import free_port
from common.transport.memory import InMemoryBus, InMemoryTransport
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

WAIT = 10.0  # a generous bound for any cross-session event on loopback


class Network:
    """Transports on one network: `join()` makes one more, as a new process would."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.bus = InMemoryBus()
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.ns = f"c{uuid.uuid4().hex[:10]}"
        self.opened: list[Transport] = []

    def join(self) -> Transport:
        if self.kind == "memory":
            t: Transport = InMemoryTransport(self.bus)
        elif not self.opened:  # the first Zenoh session listens, the others connect to it
            t = ZenohTransport.open(make_zenoh_config(listen=[self.endpoint]))
        else:
            t = ZenohTransport.open(make_zenoh_config(connect=[self.endpoint]))
            first = self.opened[0]
            wait_for(lambda: len(list(first.session.info.peers_zid())) >= len(self.opened),
                     WAIT, "the sessions to connect")
        self.opened.append(t)
        return t

    def reach(self, publisher: Transport, key: str, got: list) -> None:
        """Publish probes on `key` until the subscription has reached the publisher and one
        arrived (in memory: at once), then an end mark, which arrives after every probe (one
        link keeps the order); then forget them all."""
        def delivered() -> bool:
            publisher.publish(key, b"probe")
            return bool(got)

        wait_for(delivered, WAIT, f"the subscription on {key} to propagate", period=0.05)
        publisher.publish(key, b"probes end")
        wait_for(lambda: got[-1][-1] == b"probes end", WAIT, "the probes' end mark")
        got.clear()

    def until(self, condition: Callable[[], object], what: str) -> object:
        return wait_for(condition, WAIT, what, period=0.02)

    def close(self) -> None:
        for t in reversed(self.opened):
            t.close()


@pytest.fixture(params=["memory", "zenoh"])
def net(request) -> Iterator[Network]:
    network = Network(request.param)
    try:
        yield network
    finally:
        network.close()


def test_publications_reach_matching_subscribers_only(net):
    learner, actor = net.join(), net.join()
    got, got_other = [], []
    learner.subscribe(routes.TRANSITIONS.pattern(net.ns), lambda k, p: got.append((k, p)))
    learner.subscribe(routes.TRANSITIONS.pattern(f"{net.ns}x"),  # another cluster's learner
                      lambda k, p: got_other.append((k, p)))
    net.reach(actor, routes.TRANSITIONS.key(net.ns, 9), got)
    net.reach(actor, routes.TRANSITIONS.key(f"{net.ns}x", 9), got_other)
    actor.publish(routes.TRANSITIONS.key(net.ns, 3), b"x")
    actor.publish(routes.EPISODES.key(net.ns, 3), b"not a transition")
    actor.publish(routes.TRANSITIONS.key(f"{net.ns}x", 1), b"y")
    net.until(lambda: got and got_other, "both deliveries")
    actor.publish(routes.TRANSITIONS.key(net.ns, 4), b"z")  # after the others on one link
    net.until(lambda: len(got) == 2, "the last delivery")
    assert got == [(routes.TRANSITIONS.key(net.ns, 3), b"x"),
                   (routes.TRANSITIONS.key(net.ns, 4), b"z")]
    assert got_other == [(routes.TRANSITIONS.key(f"{net.ns}x", 1), b"y")]  # namespaces apart


def test_many_messages_arrive_complete_and_in_order(net):
    receiver, sender = net.join(), net.join()
    got: list[tuple[str, bytes]] = []
    receiver.subscribe(f"{net.ns}/data", lambda k, p: got.append((k, p)))
    net.reach(sender, f"{net.ns}/data", got)
    payload = bytes(range(256)) * 24  # about a transitions batch of one frame
    for i in range(1000):
        sender.publish(f"{net.ns}/data", i.to_bytes(4, "little") + payload)
    net.until(lambda: len(got) >= 1000, "1000 messages")
    assert [int.from_bytes(p[:4], "little") for _, p in got] == list(range(1000))
    assert all(p[4:] == payload for _, p in got)


def test_a_handlers_error_never_reaches_the_publisher_nor_stops_the_subscription(net):
    receiver, sender = net.join(), net.join()
    got: list[tuple[str, bytes]] = []

    def flaky(key: str, payload: bytes) -> None:
        got.append((key, payload))
        raise ValueError("receiver bug")

    receiver.subscribe(f"{net.ns}/x", flaky)
    net.reach(sender, f"{net.ns}/x", got)
    sender.publish(f"{net.ns}/x", b"after")  # the publisher does not see the error
    net.until(lambda: (f"{net.ns}/x", b"after") in got, "a message after the handler raised")


def test_queries_get_the_served_payload_or_none(net):
    learner, actor = net.join(), net.join()
    key = routes.WEIGHTS_LATEST.key(net.ns)
    assert actor.query(key, 1.0) is None  # nobody serves it
    served: dict[str, bytes | None] = {"w": None}
    learner.serve(key, lambda request: served["w"])
    learner.serve(f"{net.ns}/broken", lambda request: 1 / 0)
    served["w"] = b"v1" * 1000
    net.until(lambda: actor.query(key, 2.0) == b"v1" * 1000, "the queryable to answer")
    served["w"] = None
    assert actor.query(key, 2.0) is None  # it has nothing (yet): no reply
    assert actor.query(f"{net.ns}/broken", 2.0) is None  # its handler raised: no reply


def test_a_query_carries_its_payload_to_the_server(net):
    server, client = net.join(), net.join()
    key = f"{net.ns}/echo"
    server.serve(key, lambda request: b"none" if request is None else request[::-1])
    net.until(lambda: client.query(key, 2.0) == b"none", "the queryable to answer")
    assert client.query(key, 2.0, b"abc") == b"cba"
    big = bytes(range(256)) * 100  # a stack of four frames is 25.6 KB
    assert client.query(key, 2.0, big) == big[::-1]
    with pytest.raises(TypeError):
        client.query(key, 2.0, memoryview(b"x"))  # type: ignore[arg-type]


def test_liveliness_reports_tokens_alive_before_and_after_and_their_leaving(net):
    learner, early, late = net.join(), net.join(), net.join()
    early.declare_token(routes.ALIVE_ACTOR.key(net.ns, 1))
    joins: list[str] = []
    leaves: list[str] = []
    learner.watch_tokens(routes.ALIVE_ACTOR.pattern(net.ns), joins.append, leaves.append)
    net.until(lambda: joins == [routes.ALIVE_ACTOR.key(net.ns, 1)], "the already-alive token")
    token = late.declare_token(routes.ALIVE_ACTOR.key(net.ns, 2))
    late.declare_token(routes.ALIVE_LEARNER.key(net.ns))  # not an actor's: not reported
    net.until(lambda: routes.ALIVE_ACTOR.key(net.ns, 2) in joins, "the new token")
    token.close()
    token.close()  # idempotent
    net.until(lambda: leaves == [routes.ALIVE_ACTOR.key(net.ns, 2)], "the closed token")
    early.close()  # a transport's close takes its tokens with it
    net.until(lambda: routes.ALIVE_ACTOR.key(net.ns, 1) in leaves, "the closed transport's")
    assert sorted(joins) == [routes.ALIVE_ACTOR.key(net.ns, i) for i in (1, 2)]


def test_close_is_idempotent_and_final(net):
    receiver, sender = net.join(), net.join()
    got: list[tuple[str, bytes]] = []
    receiver.subscribe(f"{net.ns}/x", lambda k, p: got.append((k, p)))
    sub = sender.subscribe(f"{net.ns}/x", lambda k, p: None)
    sender.serve(f"{net.ns}/q", lambda request: b"r")
    sender.declare_token(f"{net.ns}/alive")
    sender.close()
    sender.close()
    sub.close()  # after the transport: a no-op
    with pytest.raises(RuntimeError):
        sender.publish(f"{net.ns}/x", b"1")
    with pytest.raises(RuntimeError):
        sender.subscribe(f"{net.ns}/**", lambda k, p: None)
    assert receiver.query(f"{net.ns}/q", 1.0) is None


def test_bad_input_is_refused(net):
    t = net.join()
    with pytest.raises(TypeError):
        t.publish(f"{net.ns}/b", memoryview(b"x"))  # type: ignore[arg-type]
    for bad in (f"{net.ns}//b", f"{net.ns}/b*", "", f"{net.ns}/**/*"):
        with pytest.raises(ValueError):
            t.subscribe(bad, lambda k, p: None)
    with pytest.raises(ValueError):
        t.publish(f"{net.ns}/*", b"x")  # a wildcard is not a key to publish on


def test_concurrent_publishers_lose_nothing(net):
    receiver = net.join()
    senders = [net.join() for _ in range(3)]
    count, lock = [0], threading.Lock()
    got: list[tuple[str, bytes]] = []

    def on_message(key: str, payload: bytes) -> None:
        with lock:
            count[0] += not payload.startswith(b"probe")
        got.append((key, payload))

    receiver.subscribe(f"{net.ns}/c/*", on_message)
    for i, s in enumerate(senders):
        net.reach(s, f"{net.ns}/c/{i}", got)
    threads = [threading.Thread(target=lambda s=s, i=i: [s.publish(f"{net.ns}/c/{i}", b"m")
                                                         for _ in range(300)])
               for i, s in enumerate(senders)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=WAIT)
    net.until(lambda: count[0] >= 900, "every message of every publisher")
    assert count[0] == 900


def test_in_memory_handlers_may_publish_and_unsubscribe():
    """In memory, delivery is synchronous in the publisher's thread, outside the bus lock."""
    t = InMemoryTransport(InMemoryBus())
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
