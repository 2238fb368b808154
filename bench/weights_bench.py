"""Weight publish -> all actors running the new version, vs a bare transfer (issue 7, #6).

Figure: median time, over rounds, from the BLOCK put of a weights message on `ns/weights`
until both of 2 actor processes run it (decoded, validated, checksum verified, loaded into the
standby network and swapped in), each acknowledging with a tiny message. Reference: the same
bytes put by bare Zenoh on a key whose 2 subscriber processes take the payload's bytes and
acknowledge the same way. `ratio` = figure / reference (target <= 2).

Making the message (state dict to named float32 arrays, finiteness check, CRC-32, msgpack) is
the learner's, before the put; it is measured in the same rounds and reported beside the
figure as `encode_ms` and `with_encode_ms` (put-to-running plus it).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import threading
import time

from bench.procs import free_port, stop_all
from common import keys, wire
from common.network import QNetwork, named_arrays
from common.zenoh_transport import ZenohTransport, make_zenoh_config

RECEIVERS = 2


def run(quick: bool = False) -> dict[str, float | str]:
    rounds = 10 if quick else 40
    port = free_port()
    endpoint, ns = f"tcp/127.0.0.1:{port}", f"wlat{port}"
    model = QNetwork()
    with ZenohTransport.open(make_zenoh_config(listen=[endpoint])) as t:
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
            msg = wire.Weights(version=version, tensors=named_arrays(model), env_steps=0,
                               epsilon=0.1)
            payload = wire.encode(msg)
            start = time.perf_counter()
            encode_times.append(start - began)
            t.publish(keys.weights(ns), payload, block=True)
            return start

        size = len(wire.encode(wire.Weights(version=1, tensors=named_arrays(model),
                                            env_steps=0, epsilon=0.1)))
        filler = bytes(size)

        def bare(version: int) -> float:
            payload = f"{version}:".encode() + filler[16:]
            start = time.perf_counter()
            t.publish(f"{ns}/bench/bare", payload, block=True)
            return start

        results = {}
        for mode, send in (("actor", ours), ("bare", bare)):
            procs = [subprocess.Popen([sys.executable, "-m", "bench.weights_receiver", "--mode",
                                       mode, "--id", str(i), "--connect", endpoint,
                                       "--namespace", ns], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL) for i in range(RECEIVERS)]
            alive: set[str] = set()
            watch = t.watch_tokens(keys.all_alive_actors(ns), alive.add, alive.discard)
            try:
                _wait(lambda alive=alive: len(alive) == RECEIVERS, 60)
                times = []
                for r in range(rounds + 2):  # 2 warm-up rounds
                    version = 1000 * (mode == "bare") + r + 1
                    start = send(version)
                    with cond:
                        if not cond.wait_for(lambda v=version: len(acks.get(v, ())) ==
                                             RECEIVERS, timeout=30):
                            raise TimeoutError(f"{mode}: version {version} not acknowledged")
                    if r >= 2:
                        times.append(time.perf_counter() - start)
                results[mode] = statistics.median(times)
            finally:
                watch.close()
                stop_all(procs)
    encode = statistics.median(encode_times[2:])
    return {"value": round(results["actor"] * 1e3, 2), "unit": "ms put->2 actors running",
            "reference": round(results["bare"] * 1e3, 2),
            "ratio": round(results["actor"] / results["bare"], 3),
            "encode_ms": round(encode * 1e3, 2),
            "with_encode_ms": round((results["actor"] + encode) * 1e3, 2)}


def _wait(condition, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("receivers did not come up")
        time.sleep(0.05)
