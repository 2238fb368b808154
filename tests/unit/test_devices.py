"""Where and how the learner computes: devices, mixed precision, the pipeline. Every
path runs on the CPU here (float16 with its gradient scaler included, which CUDA uses); the
CUDA tests run where a GPU is."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from support.waits import wait_for

from common.config import load_config
from common.devices import resolve_device
from learner import trainer as trainer_module
from learner.replay import Batch
from learner.trainer import Trainer, resolve_precision

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")


def a_batch(size: int = 32, seed: int = 0) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(obs=rng.integers(0, 256, (size, 4, 80, 80), dtype=np.uint8),
                 actions=rng.integers(0, 13, size), rewards=rng.normal(size=size).astype(
                     np.float32),
                 next_obs=rng.integers(0, 256, (size, 4, 80, 80), dtype=np.uint8),
                 dones=np.zeros(size, np.float32), discounts=np.full(size, 0.97, np.float32))


@pytest.fixture
def cfg():
    return load_config("improved")


def test_devices_resolve_and_cuda_is_refused_without_one():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu")


def test_precision_auto_on_a_cpu_takes_bf16_only_where_it_pays(cfg, monkeypatch):
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu, cfg) == "fp32"
    with pytest.raises(ValueError, match="fp16 is for CUDA"):
        resolve_precision("fp16", cpu, cfg)
    monkeypatch.setattr(trainer_module, "cpu_has_bf16", lambda: False)
    assert resolve_precision("auto", cpu, cfg) == "fp32"  # no probe without bf16 hardware
    monkeypatch.setattr(trainer_module, "cpu_has_bf16", lambda: True)
    monkeypatch.setattr(trainer_module, "_probe",
                        lambda cfg, device, p: {"fp32": 0.060, "bf16": 0.040}[p])
    assert resolve_precision("auto", cpu, cfg) == "bf16"
    monkeypatch.setattr(trainer_module, "_probe",
                        lambda cfg, device, p: {"fp32": 0.060, "bf16": 0.057}[p])
    assert resolve_precision("auto", cpu, cfg) == "fp32"  # 5 % is not worth it


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_mixed_precision_trains_in_float32_state_and_checkpoints_anywhere(cfg, precision):
    """The networks compute in the lower precision; parameters, optimizer state, loss and
    the weights the actors get stay float32, and the state loads into a float32 trainer.
    (float16 with its gradient scaler is what CUDA uses; it runs on the CPU too.)"""
    mixed, plain = Trainer(cfg, seed=0, precision=precision), Trainer(cfg, seed=0)
    for i in range(3):
        out = mixed.update(a_batch(seed=i))
        plain.update(a_batch(seed=i))
        assert np.isfinite(out["loss"]) and np.isfinite(out["grad_norm"])
    assert all(p.dtype == torch.float32 for p in mixed.online.parameters())
    assert all(a.dtype == np.float32 for a in mixed.weights().values())
    assert mixed.scaler.is_enabled() == (precision == "fp16")
    # Close to float32's result after the same three updates (not equal: lower precision).
    a, b = mixed.weights()["fc2.bias"], plain.weights()["fc2.bias"]
    assert np.abs(a - b).max() < 0.05 * max(np.abs(b).max(), 1e-3) + 1e-3
    state = mixed.state_dict()
    assert ("scaler" in state) == (precision == "fp16")
    other = Trainer(cfg, seed=1)
    other.load_state_dict(state)
    assert np.array_equal(other.weights()["fc1.weight"], mixed.weights()["fc1.weight"])


def batches_drawn(drawn: list[int]):
    """A `sample` function over `a_batch(seed=0)`, `a_batch(seed=1)`, ... noting each draw."""
    def sample() -> Batch:
        drawn.append(len(drawn))
        return a_batch(seed=drawn[-1])
    return sample


@pytest.mark.parametrize(("target_tau", "networks"), [(0.0, 1), (0.1, 1), (0.0, 2)])
def test_the_pipelined_trainer_makes_the_serial_updates(cfg, target_tau, networks):
    """The helper thread computes the Q-values of s' alongside the update, and the next batch
    ahead: the weights come out the same, bit for bit, with DrQ's random shift (its draws in
    the same order) and a target copy in the middle, or a Polyak target that moves after
    every update (the Q-values computed ahead from the old target are computed again), and
    for several networks, each with its own target's and its own Q-values."""
    cfg = dataclasses.replace(cfg, augment_shift=4, target_tau=target_tau, networks=networks)
    weights, batches = {}, {}
    for pipeline in (False, True):
        trainer, drawn = Trainer(cfg, seed=3, pipeline=pipeline), []
        sample = batches_drawn(drawn)
        try:
            steps = []
            for i in range(6):
                steps.append(trainer.step(sample))
                if i == 2:
                    assert trainer.sync_target(cfg.target_every) is not bool(target_tau)
        finally:
            trainer.close()
        assert trainer.updates == 6
        weights[pipeline] = trainer.weights()
        batches[pipeline] = [batch.rewards for batch, _ in steps]
        losses = [out["loss"] for _, out in steps]
        assert all(np.isfinite(losses))
    assert all(np.array_equal(weights[True][k], weights[False][k]) for k in weights[False])
    for serial, pipelined in zip(batches[False], batches[True], strict=True):
        assert np.array_equal(serial, pipelined)  # the batches as drawn, in order


def test_the_pipeline_draws_the_next_batch_during_an_update(cfg):
    trainer, drawn = Trainer(cfg, pipeline=True), []
    try:
        batch, _ = trainer.step(batches_drawn(drawn))
        assert np.array_equal(batch.rewards, a_batch(seed=0).rewards)
        wait_for(lambda: len(drawn) == 2, 10, "the next batch drawn ahead")
        batch, _ = trainer.step(batches_drawn(drawn))
        assert np.array_equal(batch.rewards, a_batch(seed=1).rewards)
    finally:
        trainer.close()
    assert len(drawn) == 3


@CUDA
def test_a_learner_update_on_cuda_matches_the_cpu(cfg):
    gpu, cpu = Trainer(cfg, seed=0, device="cuda"), Trainer(cfg, seed=0)
    for i in range(2):
        gpu.update(a_batch(seed=i))
        cpu.update(a_batch(seed=i))
    np.testing.assert_allclose(gpu.weights()["fc2.bias"], cpu.weights()["fc2.bias"],
                               rtol=1e-3, atol=1e-4)
    fed, sample = Trainer(cfg, seed=0, device="cuda", pipeline=True), batches_drawn([])
    try:  # batches drawn ahead
        for _ in range(2):
            fed.step(sample)
    finally:
        fed.close()
    np.testing.assert_allclose(fed.weights()["fc2.bias"], gpu.weights()["fc2.bias"],
                               rtol=1e-5, atol=1e-6)
    assert Trainer(cfg, device="cuda", precision=resolve_precision(
        "auto", torch.device("cuda"), cfg)).update(a_batch())["loss"] > 0
