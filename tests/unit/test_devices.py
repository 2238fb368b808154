"""Where and how the learner computes: devices, mixed precision, prefetched batches. Every
path runs on the CPU here (float16 with its gradient scaler included, which CUDA uses); the
CUDA tests run where a GPU is."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support.waits import wait_for

from common.config import load_config
from common.network import resolve_device
from learner import trainer as trainer_module
from learner.replay import Batch, Prefetcher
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


def test_prefetched_batches_are_drawn_one_ahead():
    drawn: list[int] = []

    def sample() -> int:
        drawn.append(len(drawn))
        return drawn[-1]

    batches = Prefetcher(sample)
    try:
        assert [batches.next() for _ in range(3)] == [0, 1, 2]
        wait_for(lambda: len(drawn) == 4, 10, "the next batch drawn ahead")
    finally:
        batches.close()


@CUDA
def test_a_learner_update_on_cuda_matches_the_cpu(cfg):
    gpu, cpu = Trainer(cfg, seed=0, device="cuda"), Trainer(cfg, seed=0)
    for i in range(2):
        gpu.update(a_batch(seed=i))
        cpu.update(a_batch(seed=i))
    np.testing.assert_allclose(gpu.weights()["fc2.bias"], cpu.weights()["fc2.bias"],
                               rtol=1e-3, atol=1e-4)
    assert Trainer(cfg, device="cuda", precision=resolve_precision(
        "auto", torch.device("cuda"), cfg)).update(a_batch())["loss"] > 0
