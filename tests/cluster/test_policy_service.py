"""`quadnav serve` as a process over Zenoh: the test protocol flown through it gives the report
the checkpoint gives in process; bad requests get an error answer while other clients are
served; the ONNX service answers as the PyTorch one."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from support.observations import recorded_observations
from support.procs import BIN, signal_another_thread
from support.waits import unique_namespace, wait_for

from common.protocol import routes, wire
from common.protocol.checkpoint import load_policy
from common.runtime import free_port
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config
from evaluator.metrics import METRIC_KEYS

pytestmark = pytest.mark.slow

SHIPPED = Path(__file__).resolve().parents[2] / "pretrained" / "taught-300.pt"


class Service:
    """A `quadnav serve` process and a client session to it."""

    def __init__(self, processes, ckpt: Path, *extra: str, name: str = "serve") -> None:
        self.ns, self.port = unique_namespace(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc = processes.start(name, "quadnav", "serve", "--ckpt", str(ckpt), "--listen",
                                    self.endpoint, "--namespace", self.ns, *extra)
        self.client = ZenohTransport.open(make_zenoh_config(connect=[self.endpoint]))
        self.card = json.loads(wire.decode_policy_info(wait_for(
            lambda: self.client.query(routes.POLICY_INFO.key(self.ns), 1.0), 60,
            "the service's card")).card)

    def ask(self, payload: bytes) -> wire.PolicyReply | wire.PolicyError:
        answer = self.client.query(routes.POLICY.key(self.ns), 10.0, payload)
        assert answer is not None, "no answer"
        return wire.decode_policy_answer(answer)

    def close(self, processes) -> int:
        self.client.close()
        return processes.stop(self.proc)


def test_the_test_protocol_through_the_service_gives_the_in_process_report(processes,
                                                                          tmp_path):
    service = Service(processes, SHIPPED)
    try:
        assert service.card["flights_trained"] == 300 and service.card["backend"] == "torch"
        common = ["--flights", "8", "--no-progress", "--seed", "3"]
        remote = subprocess.run(
            [str(BIN / "evaluator"), "--policy-service", service.endpoint, "--namespace",
             service.ns, "--workers", "2", "--out", str(tmp_path / "remote"), *common],
            capture_output=True, text=True, timeout=300)  # two workers: two clients at once
        local = subprocess.run(
            [str(BIN / "evaluator"), "--ckpt", str(SHIPPED), "--workers", "1", "--out",
             str(tmp_path / "local"), *common], capture_output=True, text=True, timeout=300)
    finally:
        assert service.close(processes) == 0
    assert remote.returncode == 0, remote.stderr
    assert local.returncode == 0, local.stderr
    r, e = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("remote", "local"))
    assert {k: r[k] for k in METRIC_KEYS} == {k: e[k] for k in METRIC_KEYS}
    for key in ("flights", "flights_trained", "camera", "max_steps", "weights_version"):
        assert r[key] == e[key], key
    assert r["checkpoint"] == f"service:{service.endpoint}"
    assert "answered" in (tmp_path / "logs" / "serve.err").read_text()


def test_bad_requests_get_an_error_while_other_clients_are_served(processes):
    policy = load_policy(SHIPPED)
    model = policy.network()
    want = recorded_observations(model, policy.env.camera, 24)
    with torch.inference_mode():
        best = model(torch.from_numpy(want)).numpy().argmax(1)
    assert len(set(best.tolist())) > 1, "the observations all want one action"
    service = Service(processes, SHIPPED)
    failures: list[str] = []

    def client(offset: int) -> None:
        with ZenohTransport.open(make_zenoh_config(connect=[service.endpoint])) as t:
            for i in range(offset, len(want), 3):
                payload = t.query(routes.POLICY.key(service.ns), 10.0, wire.encode(
                    wire.PolicyRequest(frames=want[i], navigator_turn_deg=-40.0)))
                answer = None if payload is None else wire.decode_policy_answer(payload)
                if not isinstance(answer, wire.PolicyReply) or answer.action != best[i]:
                    failures.append(f"stack {i}: {answer}")

    try:
        threads = [threading.Thread(target=client, args=(k,)) for k in range(3)]
        for t in threads:
            t.start()
        for bad in (b"\x93garbage", bytes(100_000), b""):
            answer = service.ask(bad)
            assert isinstance(answer, wire.PolicyError), answer
        for t in threads:
            t.join(timeout=60)
        assert not failures, failures
        answer = service.ask(wire.encode(wire.PolicyRequest(frames=want[0],
                                                            navigator_turn_deg=10.0)))
        assert isinstance(answer, wire.PolicyReply) and answer.action == best[0]
        assert answer.policy_version == load_policy(SHIPPED).weights_version
    finally:
        assert service.close(processes) == 0


def test_the_onnx_service_answers_as_the_torch_one(processes):
    policy = load_policy(SHIPPED)
    observations = recorded_observations(policy.network(), policy.env.camera, 10)
    torch_service = Service(processes, SHIPPED, name="serve-torch")
    onnx_service = Service(processes, SHIPPED, "--onnx", name="serve-onnx")
    try:
        assert onnx_service.card["backend"] == "onnx"
        for stack in observations:
            payload = wire.encode(wire.PolicyRequest(frames=stack, navigator_turn_deg=0.0))
            a, b = torch_service.ask(payload), onnx_service.ask(payload)
            assert a.action == b.action
            np.testing.assert_allclose(a.q_values, b.q_values, rtol=1e-4, atol=1e-5)
    finally:
        assert torch_service.close(processes) == 0
        assert onnx_service.close(processes) == 0


def test_the_service_stops_on_a_sigterm_given_to_any_of_its_threads(processes):
    """The kernel may give a process's SIGTERM to one of Zenoh's threads; the service must
    still stop (in ONNX Runtime's company it once waited past the test's 30 s)."""
    service = Service(processes, SHIPPED)
    service.client.close()
    signal_another_thread(service.proc.pid)
    assert service.proc.wait(30) == 0
    assert "SIGTERM: stopping" in processes.output(service.proc, "err")


def test_a_bad_checkpoint_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"junk")
    done = subprocess.run([str(BIN / "quadnav"), "serve", "--ckpt", str(tmp_path / "junk.pt")],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "junk.pt" in lines[0] and "Traceback" not in done.stderr


def test_the_documented_minimal_client_works(processes, tmp_path):
    doc = (Path(__file__).resolve().parents[2] / "docs" / "policy.md").read_text()
    code = doc.split("### A minimal client", 1)[1].split("```python\n", 1)[1].split("```")[0]
    assert 20 <= len(code.strip().splitlines()) <= 40
    service = Service(processes, SHIPPED)
    try:
        code = code.replace('"tcp/127.0.0.1:7447", "quadnav"',
                            f'"{service.endpoint}", "{service.ns}"')
        (tmp_path / "client.py").write_text(code)
        done = subprocess.run([sys.executable, str(tmp_path / "client.py")],
                              capture_output=True, text=True, timeout=60)
    finally:
        assert service.close(processes) == 0
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines] == ["0", "1", "2"]
    names = {a["name"] for a in service.card["actions"]}
    assert all(line.split()[1] in names for line in lines)
