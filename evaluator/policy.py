"""What flies the test flights: a checkpoint's value network, or a baseline.

A `Policy` is plain, picklable data (named float32 arrays, as on the wire) so it can be handed
to `spawn`ed worker processes. Loading a checkpoint checks everything a worker would trip on
later -- readable file, a state dict that fits `QNetwork` exactly, finite weights, a sane
camera and step limit -- so a bad file fails once, up front, with one line naming it,
instead of as a traceback from a worker.

Baselines (docs/design.md §4): `navigator` takes action 12 ("go forward": DQN turn 0, level)
at every step, i.e. the navigator alone; `untrained` is a freshly initialised `QNetwork` (seeded, so
every worker and every run flies the same untrained network).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.network import QNetwork, load_named_arrays, named_arrays
from common.protocol.checkpoint import CheckpointError, load_checkpoint
from common.spec import DEFAULT_CAMERA, MAX_STEPS, check_camera

BASELINES = ("navigator", "untrained")


@dataclass(frozen=True, eq=False)
class Policy:
    """A network's weights (None: the navigator alone) and where they came from."""

    name: str
    """The checkpoint's resolved path, or ``baseline:<name>``."""
    weights: dict[str, np.ndarray] | None
    flights_trained: int
    """Training flights behind the weights (0 for baselines)."""
    camera: str
    """The camera the network was trained with (the evaluation's default)."""
    max_steps: int
    """The step limit it was trained with (the evaluation's default)."""
    weights_version: int = -1
    env_steps: int = 0

    def network(self) -> QNetwork | None:
        """A `QNetwork` in eval mode holding the weights; None for the navigator baseline."""
        if self.weights is None:
            return None
        model = QNetwork().eval()
        load_named_arrays(model, self.weights)
        return model


def baseline(name: str, seed: int = 0) -> Policy:
    """The `navigator` or `untrained` baseline, with the default camera and step limit (the
    ones of checkpoints whose config lacks them, too)."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r} (known: {', '.join(BASELINES)})")
    weights = None
    if name == "untrained":
        with torch.random.fork_rng(devices=[]):  # leave the caller's RNG alone
            torch.manual_seed(seed)
            weights = named_arrays(QNetwork())
    return Policy(name=f"baseline:{name}", weights=weights, flights_trained=0,
                  camera=DEFAULT_CAMERA, max_steps=MAX_STEPS)


def from_checkpoint(path: str | Path) -> Policy:
    """The value network (`online`) of a learner checkpoint; `CheckpointError` naming the file
    when it is missing, truncated, corrupt, or does not fit `QNetwork`."""
    path = Path(path)
    state = load_checkpoint(path)
    model = QNetwork()
    online = state["online"]
    try:
        if not isinstance(online, dict):
            raise TypeError(f"'online' is a {type(online).__name__}, not a state dict")
        model.load_state_dict(online, strict=True)
    except Exception as e:  # RuntimeError for names/shapes, TypeError/AttributeError for junk
        first = str(e).strip().splitlines()
        detail = " ".join(line.strip() for line in first[:3])[:200]
        raise CheckpointError(f"{path}: network does not match QNetwork ({detail})") from None
    weights = named_arrays(model)
    bad = [name for name, a in weights.items() if not np.isfinite(a).all()]
    if bad:
        raise CheckpointError(f"{path}: non-finite weights in {', '.join(bad)}")
    camera, max_steps = _trained_env(path, state.get("config"))
    return Policy(name=str(path.resolve()), weights=weights,
                  flights_trained=_count(path, state, "flights"), camera=camera,
                  max_steps=max_steps, weights_version=_count(path, state, "weights_version"),
                  env_steps=_count(path, state, "env_steps"))


def _count(path: Path, state: dict[str, Any], key: str) -> int:
    value = state.get(key, 0)
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise CheckpointError(f"{path}: {key} must be an int >= 0, got {value!r}")
    return value


def _trained_env(path: Path, config: Any) -> tuple[str, int]:
    """(camera, max_steps) of the checkpoint's `TrainConfig` dict; defaults where absent."""
    config = config if isinstance(config, dict) else {}
    camera = config.get("camera", DEFAULT_CAMERA)
    max_steps = config.get("max_steps", MAX_STEPS)
    try:
        check_camera(camera)
    except ValueError as e:
        raise CheckpointError(f"{path}: config {e}") from None
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise CheckpointError(f"{path}: config max_steps must be an int >= 1, got {max_steps!r}")
    return camera, max_steps
