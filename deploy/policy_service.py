"""`quadnav serve`: a trained policy answering over Zenoh, for flight stacks outside this code.

    quadnav serve --ckpt pretrained/taught-300.pt [--onnx] [--listen tcp/0.0.0.0:7447]

The service declares two queryables under the namespace (the wire format's policy kinds):

- ``ns/policy``: a `wire.PolicyRequest` in (a whole depth stack, or one new frame of a named
  stream whose stack the service keeps, plus the navigator's turn), a `wire.PolicyReply` out:
  the greedy action, its Q-values, the turn, yaw rate and climb to fly, the policy version. A
  request that cannot be answered gets a `wire.PolicyError` with the reason, and the service
  serves on;
- ``ns/policy/info``: a `wire.PolicyInfo`, the policy's card (`common.spec.policy_card`: input,
  action table, camera, step limit) and where it came from.

The network runs in PyTorch, or with `--onnx` in ONNX Runtime (exported at start; the `onnx`
extra). Queries from several clients are answered concurrently; docs/policy.md has a client.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import numpy as np
import torch

from common import cli
from common.contracts import Closeable, Transport, run_role
from common.metrics import Metric, counter, gauge
from common.network import export_onnx
from common.protocol import routes, wire
from common.protocol.checkpoint import CheckpointError, PolicyCheckpoint, load_policy
from common.runtime import RateLimitedLog
from common.spec import STACK, command

log = logging.getLogger("quadnav.serve")

MAX_STREAMS = 1024
"""Streams whose stacks the service keeps; the least recently used goes beyond. Our choice."""

QValues = Callable[[np.ndarray, np.ndarray | None], np.ndarray]
"""uint8 stacks (B, 4, 80, 80) and their flight states (B, 3) (None for a network that does
not take them) -> float32 Q-values (B, 13)."""


def torch_q_values(policy: PolicyCheckpoint) -> QValues:
    model = policy.network()

    def q_values(obs: np.ndarray, state: np.ndarray | None) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.from_numpy(obs),
                         None if state is None else torch.from_numpy(state)).numpy()

    return q_values


def onnx_q_values(policy: PolicyCheckpoint) -> QValues:
    """The network exported to ONNX and run by ONNX Runtime on one thread."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise RuntimeError("--onnx needs the onnx extra: pip install 'quadnav[onnx]'") from None
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(policy.network(), Path(tmp) / "policy.onnx")
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    if policy.flight_state:
        return lambda obs, state: session.run(None, {"obs": obs, "flight_state": state})[0]
    return lambda obs, state: session.run(None, {"obs": obs})[0]


class PolicyServer:
    """A `common.contracts.Role` answering policy requests; `answer` works without a network."""

    def __init__(self, policy: PolicyCheckpoint, q_values: QValues, transport: Transport, *,
                 namespace: str = routes.DEFAULT_NAMESPACE, backend: str = "torch") -> None:
        self.q_values, self.transport = q_values, transport
        self.flight_state, self.turn_deg = policy.flight_state, policy.env.turn_deg
        self.ns = routes.check_namespace(namespace)
        self.version = policy.weights_version
        self.info = wire.encode(wire.PolicyInfo(json.dumps({**policy.card(),
                                                            "backend": backend})))
        self.answered = 0
        self.refused: collections.Counter[str] = collections.Counter()
        self._streams: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._log = RateLimitedLog(log)
        self._handles: list[Closeable] = []

    def start(self) -> None:
        t, ns = self.transport, self.ns
        self._handles += [routes.POLICY.serve(t, ns, self.answer),
                          routes.POLICY_INFO.serve(t, ns, lambda _request: self.info),
                          routes.ALIVE_POLICY.declare(t, ns)]
        log.info("serving policy v%d on %s", self.version, routes.POLICY.key(ns))

    def run(self, stop: threading.Event) -> None:
        cli.wait_until_stopped(stop)
        log.info("answered %d requests, refused %d (%s)", self.answered,
                 sum(self.refused.values()), dict(self.refused))

    def close(self) -> None:
        for handle in reversed(self._handles):
            handle.close()
        self._handles.clear()

    def metrics(self) -> list[Metric]:
        """`--metrics-port`'s figures (`common.metrics`)."""
        with self._lock:
            answered, refused, streams = self.answered, dict(self.refused), len(self._streams)
        return [counter("policy_requests_answered", "Requests answered with an action.",
                        answered),
                counter("policy_requests_refused", "Requests refused, by reason.",
                        {(r,): n for r, n in sorted(refused.items())}, labels=("reason",)),
                gauge("policy_streams", "Streams whose stacks the service keeps.", streams),
                gauge("weights_version", "The weights version served.", self.version)]

    def health(self) -> str | None:
        """Healthy while it runs: it answers whatever comes."""
        return None

    def answer(self, payload: bytes | None) -> bytes:
        """The encoded reply to one request, or the error saying why there is none."""
        try:
            request = wire.decode_policy_request(payload or b"")
            state = None
            if self.flight_state:
                if request.flight_state is None:
                    raise wire.WireError("value", "this policy takes the flight state: send "
                                                  "flight_state with every request")
                state = np.array(request.flight_state, np.float32)[None]
            stack = self._stack(request)
            q = np.asarray(self.q_values(stack[None], state)[0], np.float32)
            action = int(np.argmax(q))
            c = command(action, request.navigator_turn_deg, turn_deg=self.turn_deg)
            reply = wire.PolicyReply(action=action, q_values=q, turn_deg=c.turn_deg,
                                     yaw_rate_deg_s=c.yaw_rate_deg_s, climb_m_s=c.climb_m_s,
                                     forward_m_s=c.forward_m_s, policy_version=self.version)
        except wire.WireError as e:
            with self._lock:
                self.refused[e.reason] += 1
            self._log.warning(e.reason, "refused a request (%s): %s", e.reason, e.detail)
            return wire.encode(wire.PolicyError(reason=e.reason, detail=e.detail))
        with self._lock:
            self.answered += 1
        return wire.encode(reply)

    def _stack(self, request: wire.PolicyRequest) -> np.ndarray:
        """The stack to act on: the request's, or its stream's with the new frame pushed."""
        frames, name = request.frames, request.stream
        with self._lock:
            if len(frames) == STACK:
                stack = np.array(frames)
            elif request.reset:
                stack = np.repeat(frames, STACK, axis=0)
            elif name in self._streams:
                stack = np.concatenate([self._streams[name][1:], frames])
            else:
                raise wire.WireError("value", f"unknown stream {name!r}: start it with reset")
            if name is not None:
                self._streams[name] = stack
                self._streams.move_to_end(name)
                while len(self._streams) > MAX_STREAMS:
                    self._streams.popitem(last=False)
        return stack


def main(args: argparse.Namespace) -> NoReturn:
    """`quadnav serve`: serve until SIGINT/SIGTERM."""
    cli.setup_logging(args.log_level, "serve")

    def body() -> int:
        try:
            policy = load_policy(args.ckpt)
            q_values = onnx_q_values(policy) if args.onnx else torch_q_values(policy)
        except (CheckpointError, RuntimeError) as e:
            raise cli.UserError(str(e)) from None
        torch.set_num_threads(1)
        stop = cli.stop_on_signals()
        with cli.open_transport(args) as transport:
            server = PolicyServer(policy, q_values, transport, namespace=args.namespace,
                                  backend="onnx" if args.onnx else "torch")
            log.info("%s (%d training flights) with %s; endpoints %s", policy.path,
                     policy.flights_trained, "ONNX Runtime" if args.onnx else "PyTorch",
                     ", ".join(args.listen + args.connect) or args.zenoh_config)
            with cli.serve_metrics(args, server):
                run_role(server, stop)
        return 0

    cli.run_main("quadnav serve", body)
