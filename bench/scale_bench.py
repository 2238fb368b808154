"""Many actors through a Zenoh router: the learner's egress per weights version.

Figure (`value`): bytes the learner's process sent over TCP per weights version with N = 32
synthetic actors, every process a client of a `quadnav router` on loopback. Reference: the same
with N = 1. `ratio` = figure / reference: 1 when the router fans each version out, N when every
actor is a direct peer of the learner. The direct-peer topology at N = 32 is measured in the
same run for contrast (`peer_32_bytes_per_version`).

The learner's side is this process: the real `learner.publisher.WeightsPublisher` publishing the
paper network's weights (3.6 MB a version) through `ZenohTransport`, and a subscriber that
decodes every transition. The actors are `bench.scale_actors` processes of 8 sessions each (the
wire behaviour of an actor without its simulator). Shared memory is off everywhere, as between
hosts: on one host Zenoh would hand the weights over in shared memory and no bytes would
cross TCP. The bytes are the kernel's count (`ss -ti`: `bytes_sent`, retransmissions
included) over all of this process's TCP sockets.

At each N, two phases:
- ingest: every actor publishes transitions as fast as BLOCK lets it for a few seconds; the
  learner's decoded transitions per second (`ingest_per_s`); every transition sent must arrive;
- weights: versions published one at a time, each timed until every actor has acknowledged it
  (`latency_ms`, the median: make the message, publish, route, decode and check in every
  actor); the egress is counted over these rounds.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from bench.weights_bench import zenoh_config
from common.network import QNetwork, named_arrays
from common.protocol import routes, wire
from common.runtime import free_port, stop_processes
from common.transport.zenoh_transport import ZenohTransport
from learner.publisher import WeightsPublisher

SIZES = (1, 8, 32)
SESSIONS_PER_PROCESS = 8
TARGET_RATIO = 1.5
"""The most the egress per version may grow from 1 actor to 32 (the issue's target)."""


def run(quick: bool = False) -> dict[str, Any]:
    if shutil.which("ss") is None:
        raise RuntimeError("bench scale counts bytes with `ss` (iproute2): install it")
    rounds, seconds = (5, 3.0) if quick else (20, 10.0)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "deploy.cli", "router", "--listen",
                               endpoint, "--log-level", "WARNING"])
    try:
        by_n = {n: measure(n, rounds, seconds, endpoint, router=True) for n in SIZES}
    finally:
        stop_processes([router])
    peer = measure(SIZES[-1], rounds, seconds, f"tcp/127.0.0.1:{free_port()}", router=False)
    value, reference = by_n[SIZES[-1]]["bytes"], by_n[1]["bytes"]
    return {"value": round(value), "unit": f"bytes/version leaving the learner, "
                                            f"{SIZES[-1]} actors via a router",
            "reference": round(reference), "ratio": round(value / reference, 3),
            "target_ratio": TARGET_RATIO,
            "payload_bytes": by_n[1]["payload"],
            "peer_32_bytes_per_version": round(peer["bytes"]),
            **{f"ingest_per_s_{n}": round(m["ingest"], 1) for n, m in by_n.items()},
            **{f"latency_ms_{n}": round(m["latency"] * 1e3, 1) for n, m in by_n.items()},
            "peer_32_latency_ms": round(peer["latency"] * 1e3, 1)}


def tcp_bytes_sent(pid: int) -> int:
    """Bytes sent so far over the TCP sockets of process `pid` (open ones), per `ss`."""
    out = subprocess.run(["ss", "-tinpH"], capture_output=True, text=True, check=True).stdout
    total, ours = 0, False
    for line in out.splitlines():
        if not line[:1].isspace():  # a socket's line; its details follow, indented
            ours = f"pid={pid}," in line
        elif ours and (m := re.search(r"\bbytes_sent:(\d+)", line)):
            total += int(m.group(1))
    return total


def measure(n: int, rounds: int, seconds: float, endpoint: str, *,
            router: bool) -> dict[str, float]:
    """One topology and N: ingest rate, median weights latency, egress per version."""
    ns = f"scale{n}{'r' if router else 'p'}{free_port()}"
    network = ({"connect": [endpoint], "mode": "client"} if router
               else {"listen": [endpoint], "mode": "peer"})
    cond = threading.Condition()
    acks: dict[int, set[int]] = {}
    done: dict[int, int] = {}
    received = [0]

    def on_ack(key: str, payload: bytes) -> None:
        with cond:
            acks.setdefault(int(payload), set()).add(int(key.rsplit("/", 1)[1]))
            cond.notify_all()

    def on_done(key: str, payload: bytes) -> None:
        with cond:
            done[int(key.rsplit("/", 1)[1])] = int(payload)
            cond.notify_all()

    def on_transitions(_key: str, payload: bytes) -> None:
        batch = wire.decode_transitions(payload)
        with cond:
            received[0] += len(batch.actions)
            cond.notify_all()

    def wait(condition: Callable[[], bool], timeout: float, what: str) -> None:
        with cond:
            if not cond.wait_for(condition, timeout=timeout):
                raise TimeoutError(f"scale N={n}: {what}")

    with ZenohTransport.open(zenoh_config(False, **network)) as t:
        alive: set[str] = set()
        t.subscribe(f"{ns}/bench/ack/*", on_ack)
        t.subscribe(f"{ns}/bench/done/*", on_done)
        t.subscribe(routes.TRANSITIONS.pattern(ns), on_transitions)
        watch = t.watch_tokens(routes.ALIVE_ACTOR.pattern(ns), alive.add, alive.discard)
        actors = [subprocess.Popen(
            [sys.executable, "-m", "bench.scale_actors", "--first-id", str(first),
             "--sessions", str(min(SESSIONS_PER_PROCESS, n - first)), "--connect", endpoint,
             "--namespace", ns, *([] if router else ["--peer"])])
            for first in range(0, n, SESSIONS_PER_PROCESS)]
        publisher = WeightsPublisher(t, ns)
        try:
            deadline = time.monotonic() + 120
            while len(alive) < n:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"scale N={n}: {len(alive)} of {n} actors came up")
                time.sleep(0.1)
            time.sleep(1.0)  # every actor's subscriptions known to the router

            t.publish(f"{ns}/bench/go", str(seconds).encode())
            began = time.monotonic()
            wait(lambda: len(done) == n, seconds + 120, "actors to finish sending")
            sent = sum(done.values())
            wait(lambda: received[0] >= sent, 60, f"{sent} transitions to arrive")
            ingest = received[0] / (time.monotonic() - began)

            tensors = named_arrays(QNetwork())
            payload = len(wire.encode(wire.Weights(version=1, tensors=tensors, env_steps=0,
                                                   epsilon=0.1)))
            ids = set(range(n))
            latencies = []
            for warm in (True, False):  # a first round per actor untimed, uncounted
                before = tcp_bytes_sent(os.getpid())
                for _ in range(1 if warm else rounds):
                    start = time.perf_counter()
                    version = publisher.publish(tensors, env_steps=0, epsilon=0.1,
                                                env_steps_allowed=0)
                    wait(lambda v=version: acks.get(v, set()) >= ids, 60,
                         f"version {version} to reach every actor")
                    latencies.append(time.perf_counter() - start)
                sent_bytes = tcp_bytes_sent(os.getpid()) - before
            latencies = latencies[1:]
        finally:
            publisher.close()
            watch.close()
            stop_processes(actors)
    return {"ingest": ingest, "latency": statistics.median(latencies),
            "bytes": sent_bytes / rounds, "payload": payload,
            "rounds": rounds, "processes": math.ceil(n / SESSIONS_PER_PROCESS)}
