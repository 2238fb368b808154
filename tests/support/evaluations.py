"""Checkpoint announcements and evaluation reports, as the follow tests send and read them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from common.contracts import Transport
from common.protocol import routes, wire
from common.protocol.checkpoint import load_checkpoint, save_checkpoint
from evaluator import report
from evaluator.metrics import Evaluation

REPORT_KEYS = {"checkpoint", "flights_trained", "flights", "split", "collision_rate",
               "success_rate", "timeout_rate", "reward_per_step_mean", "reward_per_step_stderr",
               "steps_mean", "seed"}
"""What every report.json has at top level (docs/design.md §4)."""


def bad_checkpoints(good: Path, directory: Path) -> list[str]:
    """Checkpoints a user might hand the evaluator, made from `good` in `directory`: missing,
    truncated, random bytes, a wrong shape, a missing tensor, a NaN, a step limit the env
    would refuse. Returns their names."""
    data = good.read_bytes()
    (directory / "truncated.pt").write_bytes(data[: len(data) // 3])
    (directory / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    state = load_checkpoint(good)
    state["online"]["fc1.weight"] = torch.zeros(512, 100)
    save_checkpoint(directory / "wrong-shape.pt", state)
    state = load_checkpoint(good)
    del state["online"]["fc2.bias"]
    save_checkpoint(directory / "missing-tensor.pt", state)
    state = load_checkpoint(good)
    state["online"]["conv1.bias"][0] = float("nan")
    save_checkpoint(directory / "nan.pt", state)
    state = load_checkpoint(good)
    state["config"]["max_steps"] = 0
    save_checkpoint(directory / "bad-env.pt", state)
    return ["missing.pt", "truncated.pt", "random.pt", "wrong-shape.pt", "missing-tensor.pt",
            "nan.pt", "bad-env.pt"]


def announce(transport: Transport, ns: str, path: Path | str, flights: int) -> None:
    """What the learner publishes when it wrote a checkpoint."""
    routes.CHECKPOINTS.publish(transport, ns, wire.CheckpointAnnouncement(
        path=str(path), flights=flights, env_steps=0, weights_version=0))


def evaluated(out_dir: Path) -> list[str]:
    """The checkpoints `out_dir`'s report has evaluations of, in its order."""
    return [e.checkpoint for e in report.load_evaluations(out_dir)]


def an_evaluation(checkpoint: str, flights_trained: int, collision: float,
                  **fields: object) -> Evaluation:
    """A hand-made evaluation: `collision` of the flights collided, the rest reached the goal;
    `fields` set any other field (the protocol's, say)."""
    return Evaluation(**{
        "checkpoint": checkpoint, "flights_trained": flights_trained, "flights": 10,
        "split": "test", "seed": 0, "epsilon": 0.0, "collision_rate": collision,
        "success_rate": 1 - collision, "timeout_rate": 0.0,
        "reward_per_step_mean": 0.5 - collision, "reward_per_step_stderr": 0.2,
        "steps_mean": 9.0, "camera": "fast", "max_steps": 40, "weights_version": 1, **fields})
