"""Where the networks compute: the `--device` and `--precision` names the learner and the
evaluator take (the learner's "auto" precision is `learner.trainer.resolve_precision`)."""

from __future__ import annotations

import torch

DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
"""The learner's `--precision` choices (`learner.trainer.resolve_precision`)."""


def resolve_device(name: str) -> torch.device:
    """`--device`: "auto" is CUDA when present, else the CPU; `ValueError` for "cuda" on a
    machine without it."""
    if name not in DEVICES:
        raise ValueError(f"unknown device {name!r} (one of {', '.join(DEVICES)})")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda, but torch sees no CUDA device here")
    return torch.device(name)
