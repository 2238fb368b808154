"""The network exported to ONNX (`python -m learner.checkpoint export-onnx`) acts as the
checkpoint does on recorded observations, and its sidecar says how to fly it; a policy file of
several networks (`export --ensemble`) flies as their mean everywhere."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from support.observations import recorded_observations

from common.config import load_config
from common.network import QNetwork, export_onnx
from common.protocol.checkpoint import load_policy
from common.spec import ACTIONS, NUM_ACTIONS
from deploy.policy_service import onnx_q_values, torch_q_values
from learner import state as state_io
from learner.checkpoint import main as checkpoint_tool
from learner.ledger import Ledger
from learner.trainer import Trainer

SHIPPED = Path(__file__).resolve().parents[2] / "pretrained" / "taught-300.pt"
"""A trained network: its greedy actions differ from one observation to the next."""
TOLERANCE = {"rtol": 1e-4, "atol": 1e-5}
"""How close ONNX Runtime's Q-values are to PyTorch's (float32, different kernels)."""


def test_the_exported_network_acts_as_the_checkpoint(tmp_path):
    src = SHIPPED
    out = tmp_path / "exported" / "policy.onnx"
    assert checkpoint_tool(["export-onnx", str(src), str(out)]) == 0
    policy = load_policy(src)
    model = policy.network()
    obs = recorded_observations(model, policy.env.camera, 60)
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    (inp,), (outp,) = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.type, inp.shape[1:]) == ("obs", "tensor(uint8)", [4, 80, 80])
    assert (outp.name, outp.shape[1:]) == ("q_values", [NUM_ACTIONS])
    with torch.inference_mode():
        want = model(torch.from_numpy(obs)).numpy()
    for rows in (slice(None), slice(0, 1), slice(7, 10)):  # the batch size is dynamic
        got, expected = session.run(None, {"obs": obs[rows]})[0], want[rows]
        np.testing.assert_allclose(got, expected, **TOLERANCE)
        assert (got.argmax(1) == expected.argmax(1)).all()
    assert len({int(a) for a in want.argmax(1)}) > 1, "the observations all want one action"
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["camera"]["mode"] == policy.env.camera == "wide" and card["max_steps"] == 150
    assert card["flights_trained"] == 300 and card["weights_version"] == policy.weights_version
    assert [(a["turn_deg"], a["climb_m_s"]) for a in card["actions"]] == [
        (a.turn_deg, float(int(a.altitude))) for a in ACTIONS]
    assert card["input"]["name"] == inp.name and card["output"]["name"] == outp.name


def test_a_flight_state_network_exports_with_its_second_input(tmp_path):
    torch.manual_seed(0)
    model = QNetwork(flight_state=True).eval()
    session = ort.InferenceSession(str(export_onnx(model, tmp_path / "policy.onnx")),
                                   providers=["CPUExecutionProvider"])
    assert [(i.name, i.type) for i in session.get_inputs()] == [
        ("obs", "tensor(uint8)"), ("flight_state", "tensor(float)")]
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (5, 4, 80, 80), dtype=np.uint8)
    state = rng.normal([0, 20, 2], [2, 10, 1], (5, 3)).astype(np.float32)
    got = session.run(None, {"obs": obs, "flight_state": state})[0]
    with torch.inference_mode():
        want = model(torch.from_numpy(obs), torch.from_numpy(state)).numpy()
    np.testing.assert_allclose(got, want, **TOLERANCE)
    # the policy service's two backends agree on a checkpoint trained with it
    cfg = dataclasses.replace(load_config("smoke"), flight_state=True)
    saved = state_io.save(tmp_path / "run", 1, Trainer(cfg), Ledger(1), 1, cfg)
    policy = load_policy(saved.path)
    np.testing.assert_allclose(onnx_q_values(policy)(obs, state),
                               torch_q_values(policy)(obs, state), **TOLERANCE)


def test_a_layer_norm_checkpoint_exports_and_both_backends_agree(tmp_path):
    cfg = dataclasses.replace(load_config("smoke"), layer_norm=True)
    trainer = Trainer(cfg)
    with torch.no_grad():  # a gain and bias of its own, so that the export must carry them
        trainer.online.norm.weight.uniform_(0.5, 1.5)
        trainer.online.norm.bias.uniform_(-0.1, 0.1)
    saved = state_io.save(tmp_path / "run", 1, trainer, Ledger(1), 1, cfg)
    policy = load_policy(saved.path)
    assert policy.network().layer_norm
    obs = np.random.default_rng(0).integers(0, 256, (5, 4, 80, 80), dtype=np.uint8)
    with torch.inference_mode():
        want = trainer.online(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(torch_q_values(policy)(obs, None), want, **TOLERANCE)
    np.testing.assert_allclose(onnx_q_values(policy)(obs, None), want, **TOLERANCE)


def test_an_ensemble_file_flies_serves_and_exports_as_the_mean_of_its_networks(tmp_path,
                                                                             capsys):
    """`export --ensemble 3`: a checkpoint and the two networks saved before it (a policy
    snapshot among them) in one policy file, whose every backend gives the mean Q-values."""
    cfg, run = load_config("smoke"), tmp_path / "run"
    trainers = [Trainer(cfg, seed=n) for n in range(3)]  # three different networks
    state_io.save(run, 1, trainers[0], Ledger(1), 1, cfg)
    state_io.save_policy(run, 2, trainers[1], 20, 2, cfg)
    last = state_io.save(run, 3, trainers[2], Ledger(1), 3, cfg).path
    out = tmp_path / "ensemble.pt"
    assert checkpoint_tool(["export", "--ensemble", "3", str(last), str(out)]) == 0
    policy = load_policy(out)
    assert policy.networks == 3 and policy.card()["networks"] == 3
    assert policy.flights_trained == 3
    obs = np.random.default_rng(0).integers(0, 256, (5, 4, 80, 80), dtype=np.uint8)
    with torch.inference_mode():
        want = torch.stack([t.online(torch.from_numpy(obs)) for t in trainers]).mean(0).numpy()
    np.testing.assert_allclose(torch_q_values(policy)(obs, None), want, **TOLERANCE)
    np.testing.assert_allclose(onnx_q_values(policy)(obs, None), want, **TOLERANCE)
    assert load_policy(last).networks == 1

    assert checkpoint_tool(["export", "--ensemble", "4", str(last), str(out)]) == 2
    other = dataclasses.replace(cfg, camera="default")
    odd = state_io.save(run, 4, Trainer(other), Ledger(1), 4, other).path
    assert checkpoint_tool(["export", "--ensemble", "2", str(odd), str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "needs 3 networks" in err[0] and "cannot fly as one" in err[1]
    assert load_policy(out).networks == 3  # the refused exports left the file alone


def test_a_bad_checkpoint_is_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert checkpoint_tool(["export-onnx", str(tmp_path / "junk.pt"),
                            str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "junk.pt" in err[0]
    assert not (tmp_path / "x.onnx").exists()
