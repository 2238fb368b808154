"""Policy service latency: request -> reply through `quadnav serve` on loopback, vs in-process.

Figure: the median time from a client's request to its decoded reply, through a `quadnav
serve` process over Zenoh on loopback, with the PyTorch backend. Each request carries one new
80x80 frame of a stream, as a flight stack sends it; the service keeps the stack. The shipped
checkpoint is served, and the frames are real ones from flights. The p99 is reported too,
and both again for `--onnx` (ONNX Runtime).
Reference: one batch-1 forward pass of the same network in this process (PyTorch, one
thread, `greedy_actions`), in the same run.
`ratio` = service p50 / reference p50 (target <= 3).

The three are measured in alternating blocks, so that a drift of the machine falls on all
alike.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from common.network import greedy_actions
from common.protocol import routes, wire
from common.protocol.checkpoint import load_policy
from common.runtime import free_port, stop_processes
from common.sim.env import QuadNavEnv
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

SHIPPED = Path(__file__).resolve().parents[1] / "pretrained" / "taught-300.pt"
BLOCKS = 10
WARMUP = 30


def run(quick: bool = False) -> dict[str, float | str]:
    torch.set_num_threads(1)
    per_block = 20 if quick else 200
    policy = load_policy(SHIPPED)
    model = policy.network()
    frames = _frames(policy.env.camera, 64)
    ns, ports = f"pbench{free_port()}", {"torch": free_port(), "onnx": free_port()}
    procs = [subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "serve", "--ckpt", str(SHIPPED), "--listen",
         f"tcp/127.0.0.1:{port}", "--namespace", ns, *(["--onnx"] if mode == "onnx" else [])],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for mode, port in ports.items()]
    clients: dict[str, ZenohTransport] = {}
    times: dict[str, list[float]] = {"torch": [], "onnx": [], "in_process": []}
    try:
        for mode, port in ports.items():
            clients[mode] = ZenohTransport.open(make_zenoh_config(
                connect=[f"tcp/127.0.0.1:{port}"]))
            _wait_for_service(clients[mode], ns)
        steps = {mode: 0 for mode in ports}

        def through(mode: str) -> float:
            i = steps[mode]
            steps[mode] += 1
            request = wire.encode(wire.PolicyRequest(
                frames=frames[i % len(frames)][None], stream=mode, reset=i % 150 == 0,
                navigator_turn_deg=0.0))
            start = time.perf_counter()
            answer = clients[mode].query(routes.POLICY.key(ns), 10.0, request)
            reply = wire.decode_policy_answer(answer)
            took = time.perf_counter() - start
            assert isinstance(reply, wire.PolicyReply), reply
            return took

        stacks = [np.stack([frames[(i + k) % len(frames)] for k in range(4)])
                  for i in range(len(frames))]

        def in_process(i: int) -> float:
            start = time.perf_counter()
            greedy_actions(model, stacks[i % len(stacks)][None])
            return time.perf_counter() - start

        for mode in ports:
            for _ in range(WARMUP):
                through(mode)
        for i in range(WARMUP):
            in_process(i)
        for _ in range(BLOCKS):
            for mode in ports:
                times[mode] += [through(mode) for _ in range(per_block)]
            times["in_process"] += [in_process(i) for i in range(per_block)]
    finally:
        for client in clients.values():
            client.close()
        stop_processes(procs)
    ms = {mode: (_pct(t, 50) * 1e3, _pct(t, 99) * 1e3) for mode, t in times.items()}
    return {"value": round(ms["torch"][0], 3), "unit": "ms request->reply (p50, torch)",
            "reference": round(ms["in_process"][0], 3),
            "ratio": round(ms["torch"][0] / ms["in_process"][0], 3),
            "torch_p99_ms": round(ms["torch"][1], 3), "onnx_p50_ms": round(ms["onnx"][0], 3),
            "onnx_p99_ms": round(ms["onnx"][1], 3),
            "onnx_ratio": round(ms["onnx"][0] / ms["in_process"][0], 3),
            "in_process_p99_ms": round(ms["in_process"][1], 3),
            "requests_per_mode": len(times["torch"])}


def _frames(camera: str, n: int) -> list[np.ndarray]:
    """`n` consecutive new frames of navigator flights on the test split."""
    env = QuadNavEnv(split="test", camera=camera)
    try:
        obs, _ = env.reset(seed=0)
        frames = [obs[-1]]
        while len(frames) < n:
            obs, _, terminated, truncated, _ = env.step(12)
            frames.append(obs[-1])
            if terminated or truncated:
                obs, _ = env.reset()
        return frames
    finally:
        env.close()


def _wait_for_service(client: ZenohTransport, ns: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while client.query(routes.POLICY_INFO.key(ns), 1.0) is None:
        if time.monotonic() > deadline:
            raise TimeoutError("the policy service did not come up")
        time.sleep(0.2)


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if q != 50 else statistics.median(values)
