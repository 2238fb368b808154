"""Weight publish -> all actors running the new version, vs a bare transfer.

Figure: median time, over rounds, from the publish of a weights message on `ns/weights`
(`ZenohTransport.publish`, BLOCK) until both of 2 actor processes run it (decoded, validated,
checksum verified, loaded into the standby network and swapped in), each acknowledging with a
tiny message. Reference: the same number of bytes put by a bare Zenoh publisher (BLOCK) on a
key whose 2 subscriber processes take the payload's bytes and acknowledge the same way.
`ratio` = figure / reference (target <= 2).

Both modes' receivers run at once (each idle in the other's rounds); the modes alternate in
blocks of `BLOCK` rounds, each block after one untimed round (and all after `WARMUP` untimed
rounds per mode), so that drift on the machine falls on both alike. It runs twice: as
deployed on one host (Zenoh's shared memory on, its default: the publish writes the message
once into shared memory that both actors map) and with shared memory off in every process, as
between hosts (`tcp_*`: the bytes cross TCP to each actor).

Making the message (state dict to named float32 arrays, finiteness check, checksum, framing)
is the learner's, before the publish; it is measured in the same rounds and reported beside
the figure as `encode_ms` and `with_encode_ms` (publish-to-running plus it).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import threading
import time

import zenoh

from common.network import QNetwork, named_arrays
from common.protocol import routes, wire
from common.runtime import free_port, stop_processes
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

RECEIVERS = 2  # per mode
BLOCK = 5
#: Untimed rounds per mode first: a first use of each buffer of a shared-memory pool (ours is
#: SHM_POOL_BYTES = 32 MiB, about 9 weights messages) maps fresh pages in every process; in
#: training that happens in the first few publications only.
WARMUP = 12


def run(quick: bool = False) -> dict[str, float | str]:
    rounds = 10 if quick else 40
    shm = _measure(rounds, shared_memory=True)
    tcp = _measure(rounds, shared_memory=False)
    return {"value": round(shm["actor"] * 1e3, 2), "unit": "ms publish->2 actors running",
            "reference": round(shm["bare"] * 1e3, 2),
            "ratio": round(shm["actor"] / shm["bare"], 3),
            "tcp_ms": round(tcp["actor"] * 1e3, 2), "tcp_reference_ms": round(tcp["bare"] * 1e3, 2),
            "tcp_ratio": round(tcp["actor"] / tcp["bare"], 3),
            "encode_ms": round(shm["encode"] * 1e3, 2),
            "with_encode_ms": round((shm["actor"] + shm["encode"]) * 1e3, 2)}


def zenoh_config(shared_memory: bool, **endpoints: list[str]) -> zenoh.Config:
    """The benchmark's session config (the receivers use it too)."""
    config = make_zenoh_config(**endpoints)
    config.insert_json5("transport/shared_memory/enabled", "true" if shared_memory else "false")
    return config


def _measure(rounds: int, *, shared_memory: bool) -> dict[str, float]:
    """Median seconds per mode ("actor", "bare") and of making the message ("encode")."""
    port = free_port()
    endpoint, ns = f"tcp/127.0.0.1:{port}", f"wlat{port}"
    model = QNetwork()
    with ZenohTransport.open(zenoh_config(shared_memory, listen=[endpoint])) as t:
        acks: dict[int, set[int]] = {}
        cond = threading.Condition()

        def on_ack(key: str, payload: bytes) -> None:
            with cond:
                acks.setdefault(int(payload), set()).add(int(key.rsplit("/", 1)[1]))
                cond.notify_all()

        t.subscribe(f"{ns}/bench/ack/*", on_ack)
        encode_times: list[float] = []

        def ours(version: int) -> float:
            began = time.perf_counter()
            payload = wire.encode(wire.Weights(version=version, tensors=named_arrays(model),
                                               env_steps=0, epsilon=0.1))
            start = time.perf_counter()
            encode_times.append(start - began)
            t.publish(routes.WEIGHTS.key(ns), payload, block=True)
            return start

        filler = bytes(len(wire.encode(wire.Weights(version=1, tensors=named_arrays(model),
                                                    env_steps=0, epsilon=0.1))))
        bare_pub = t.session.declare_publisher(
            f"{ns}/bench/bare", congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)

        def bare(version: int) -> float:
            payload = f"{version}:".encode() + filler[16:]
            start = time.perf_counter()
            bare_pub.put(payload)
            return start

        modes = {"actor": (ours, range(RECEIVERS)),
                 "bare": (bare, range(RECEIVERS, 2 * RECEIVERS))}
        procs = [subprocess.Popen([sys.executable, "-m", "bench.weights_receiver", "--mode",
                                   mode, "--id", str(i), "--connect", endpoint,
                                   "--namespace", ns,
                                   *([] if shared_memory else ["--no-shared-memory"])],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                 for mode, (_, ids) in modes.items() for i in ids]
        alive: set[str] = set()
        watch = t.watch_tokens(routes.ALIVE_ACTOR.pattern(ns), alive.add, alive.discard)
        times: dict[str, list[float]] = {mode: [] for mode in modes}
        try:
            _wait(lambda: len(alive) == len(procs), 60)
            version = 0

            def round_trip(mode: str) -> float:
                nonlocal version
                send, ids = modes[mode]
                version += 1
                start = send(version)
                with cond:
                    if not cond.wait_for(lambda v=version: acks.get(v, set()) >= set(ids),
                                         timeout=30):
                        raise TimeoutError(f"{mode}: version {version} not acknowledged")
                return time.perf_counter() - start

            for mode in modes:  # every buffer of the shared-memory pools used once
                for _ in range(WARMUP):
                    round_trip(mode)
            for _ in range(rounds // BLOCK):
                for mode in modes:
                    round_trip(mode)  # a block starts after one untimed round
                    times[mode] += [round_trip(mode) for _ in range(BLOCK)]
        finally:
            watch.close()
            stop_processes(procs)
    return {**{mode: statistics.median(ts) for mode, ts in times.items()},
            "encode": statistics.median(encode_times)}


def _wait(condition, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("receivers did not come up")
        time.sleep(0.05)
