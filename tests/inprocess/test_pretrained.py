"""The shipped checkpoint: it loads, keeps its training settings, and still flies.

It is the `taught` preset's median seed of ten at 300 flights (`improved` with the planner
teaching in training, its pre-training updates, its decaying learning rate and three value
networks flying as one; it flies from its frames alone), chosen by the rule of
docs/results.md. docs/results.md has its full 1,000-flight evaluation (2.8 % collisions,
97.2 % successes); here its first 100 test flights, the same flights (2 collided when it was
shipped, on an AMD EPYC of the Zen 5 generation), as a regression guard with room for the
sampling error of 100 flights at the 1,000 flights' rate (two standard errors, about 3 points
for either rate) and for another CPU's rounding.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from common.config import TrainConfig, load_config
from common.protocol.checkpoint import load_checkpoint, load_policy
from evaluator.metrics import compute_metrics
from evaluator.policy import from_checkpoint
from evaluator.protocol import FlightSettings, run_flights

SHIPPED = Path(__file__).resolve().parents[2] / "pretrained" / "taught-300.pt"


def test_the_shipped_checkpoint_is_the_taught_preset_at_300_flights():
    policy = from_checkpoint(SHIPPED)
    assert policy.flights_trained == 300 and policy.env.navigator_climb == 0.0
    assert (policy.env.camera, policy.env.max_steps) == ("wide", 150)
    shipped = load_policy(SHIPPED)
    assert not shipped.flight_state  # its frames alone: the ONNX file's one input
    # trained with the taught preset; options added since are at their defaults (off)
    config = TrainConfig.from_dict(load_checkpoint(SHIPPED)["config"])
    assert config == load_config("taught")
    # its three networks fly as one; the file holds them alone (no target copies, no Adam)
    assert shipped.networks == config.networks == 3
    assert SHIPPED.stat().st_size < 4_000_000 * config.networks


@pytest.mark.slow
def test_the_shipped_checkpoint_avoids_obstacles_on_unseen_places():
    policy = from_checkpoint(SHIPPED)
    settings = FlightSettings(split="test", env=policy.env)
    metrics = compute_metrics(run_flights(policy, settings, 100, workers=2, progress=False))
    assert metrics["collision_rate"] <= 0.06
    assert metrics["success_rate"] >= 0.94
