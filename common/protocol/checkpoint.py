"""The checkpoint format, `RUN_DIR/checkpoints/flights-NNNNNN.pt`: atomic writes, safe reads.

The learner writes checkpoints, the evaluator reads them; this module is the format both
follow, the second one between roles after the wire. A checkpoint is a `torch.save`d dict of
tensors, ints, floats and strings only, so it loads with `torch.load(weights_only=True)`: no
pickle of arbitrary objects ever runs.

- `format` (int, `FORMAT`), `flights`, `env_steps`, `weights_version` (ints);
- `online`, `target`: state dicts of the value and target networks (`common.network.QNetwork`;
  the tensors of the wire's weights message; of a `QEnsemble`, names `members.K.*`, for a run
  of several networks, `networks`); `optimizer`: Adam's;
- `counters`: the learner's counters (env_steps, flights, updates, weights_version,
  transitions_received, _lost, _dropped, messages_rejected, trainable_steps, target_syncs, resets);
  `actor_seq`: the next transition number expected from each actor (str id -> int);
- `config`: the `TrainConfig` as a dict;
- `replay` (optional): ``{"file": "replay/flights-NNNNNN.pt", "id": str}``, the replay buffer
  saved with this checkpoint, relative to the run directory. That file (`save_replay`) holds
  the buffer's `state_dict` and the same `id`: a replay whose id differs belongs to another
  save and is not used. Frames are stored once, so it takes about 8 KB per transition; only
  the newest checkpoint's replay is kept.

A *policy* file (`export_policy`; `python -m learner.checkpoint export SRC DST`) keeps only
what the evaluator needs -- `online`, `config` and the counts, about 3.6 MB instead of ~11 --
and cannot resume training (`resume_state` says so). The learner writes such files itself
every `policy_every` training flights, to `RUN_DIR/policies/flights-NNNNNN.pt` (the
snapshots `evaluator --ensemble` flies with a checkpoint; `list_networks`).

Written to a temporary file in the same directory, fsynced, then renamed over the final name
(`common.runtime.atomic_write`): a reader, or a learner killed mid-write, never sees half a file.
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.ensemble import QEnsemble, flying, split_members
from common.network import QNetwork, named_arrays, takes_flight_state
from common.runtime import atomic_file, atomic_write
from common.spec import PolicyEnv, policy_card

FORMAT = 1
POLICY_KEYS = frozenset({"online", "config", "flights"})
"""What every checkpoint holds: enough for `evaluator --ckpt`."""
TRAINING_KEYS = frozenset({"target", "optimizer", "counters"})
"""What `learner --resume` needs besides."""
_NAME = re.compile(r"^flights-(\d{6,})\.pt$")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file."""


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def checkpoint_path(run_dir: str | Path, flights: int) -> Path:
    return checkpoint_dir(run_dir) / f"flights-{flights:06d}.pt"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """The run's checkpoints in training order (by flights)."""
    return [p for _, p in _by_flights(checkpoint_dir(run_dir))]


def policy_dir(run_dir: str | Path) -> Path:
    """Where the learner's policy snapshots go (`policy_every`)."""
    return Path(run_dir) / "policies"


def policy_path(run_dir: str | Path, flights: int) -> Path:
    return policy_dir(run_dir) / f"flights-{flights:06d}.pt"


def list_networks(run_dir: str | Path) -> list[Path]:
    """The run's checkpoints and policy snapshots together, in training order; where both
    exist for one flight count, the checkpoint."""
    found = dict(_by_flights(policy_dir(run_dir)))
    found.update(_by_flights(checkpoint_dir(run_dir)))
    return [found[flights] for flights in sorted(found)]


def run_dir_of(path: str | Path) -> Path | None:
    """The run directory of a checkpoint or policy snapshot file; None for a file elsewhere."""
    path = Path(path)
    return path.parent.parent if path.parent.name in ("checkpoints", "policies") else None


def _by_flights(folder: Path) -> list[tuple[int, Path]]:
    found = [(int(m.group(1)), p) for p in folder.glob("flights-*.pt")
             if (m := _NAME.match(p.name))]
    return sorted(found)


def replay_dir(run_dir: str | Path) -> Path:
    """Where a run's replay files go (the newest only is kept)."""
    return Path(run_dir) / "replay"


def replay_path(run_dir: str | Path, flights: int) -> Path:
    """Where the replay saved with `checkpoint_path(run_dir, flights)` goes."""
    return replay_dir(run_dir) / f"flights-{flights:06d}.pt"


def save_replay(path: str | Path, state: dict[str, Any], replay_id: str) -> Path:
    """Atomically and durably write a replay buffer's `state` under `replay_id`, streamed to
    the file (it can be gigabytes: no copy in memory)."""
    with atomic_file(path, durable=True) as f:
        torch.save({"format": FORMAT, "id": replay_id, **state}, f)
    return Path(path)


def load_replay(path: str | Path, replay_id: str) -> dict[str, Any]:
    """A replay saved by `save_replay` under `replay_id`; `CheckpointError` naming the file
    when it is missing, unreadable, or another save's."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:
        raise CheckpointError(f"{path}: unreadable replay ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:120] if str(e) else ''})") from None
    if not isinstance(state, dict) or state.get("id") != replay_id:
        raise CheckpointError(f"{path}: the replay of another save")
    return state


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Atomically and durably write `state` (plus `format`) to `path`."""
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, **state}, buffer)
    return atomic_write(path, buffer.getvalue(), durable=True)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint with `weights_only=True`; `CheckpointError` naming the file if it is
    missing, truncated, corrupt, or not a quadnav checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, zip errors
        raise CheckpointError(f"{path}: unreadable or corrupt checkpoint "
                              f"({type(e).__name__}: {str(e).splitlines()[0][:120]})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a quadnav checkpoint (format {FORMAT})")
    missing = POLICY_KEYS - set(state)
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(sorted(missing))}")
    return state


def resume_state(path: str | Path) -> dict[str, Any]:
    """`load_checkpoint`, and it must hold the training state too (not a policy file)."""
    state = load_checkpoint(path)
    missing = TRAINING_KEYS - set(state)
    if missing:
        raise CheckpointError(f"{path}: cannot resume training from it: it lacks "
                              f"{', '.join(sorted(missing))} (a policy file?)")
    return state


def export_policy(src: str | Path, dst: str | Path, *, online: bool = False) -> Path:
    """Write the evaluation-only part of checkpoint `src` to `dst` (atomically). With
    `online`, the value network flies from it even where the run kept an average of it
    (`policy_ema`): the file leaves the average out, so the two can be tested apart."""
    return save_checkpoint(dst, _policy_part(load_checkpoint(src), online=online))


def _policy_part(state: dict[str, Any], *, online: bool = False) -> dict[str, Any]:
    """What of a checkpoint's `state` a policy file keeps (`ema` too unless `online`)."""
    keep = POLICY_KEYS | {"env_steps", "weights_version"} | (set() if online else {"ema"})
    return {k: v for k, v in state.items() if k in keep}


@dataclass(frozen=True, eq=False)
class PolicyCheckpoint:
    """What flies: a checkpoint's value network, checked, with the settings it was trained
    with and its counts."""

    path: Path
    weights: dict[str, np.ndarray]
    """The network that flies, as named float32 arrays (the wire's tensors): the `ema` one
    where the run kept one (`policy_ema`), else `online`."""
    env: PolicyEnv
    """The env settings it was trained in, and flies in."""
    flights_trained: int
    weights_version: int
    env_steps: int
    ensemble_with: tuple[dict[str, np.ndarray], ...] = ()
    """Earlier networks of its run flying with `weights` as one, oldest first: each action is
    the argmax of the mean of their Q-values (`combine`; a file of `export_ensemble`);
    empty: `weights` alone."""

    @property
    def flight_state(self) -> bool:
        """Whether its network takes the flight state beside the frames."""
        return takes_flight_state(self.weights)

    @property
    def networks(self) -> int:
        """How many networks fly as one (1: a single network)."""
        return 1 + len(self.ensemble_with)

    def network(self) -> QNetwork | QEnsemble:
        """A `QNetwork` in eval mode holding the weights; a `QEnsemble` of them all for an
        ensemble."""
        return flying(*self.ensemble_with, self.weights)

    def card(self) -> dict[str, Any]:
        """How to fly it elsewhere (`common.spec.policy_card`) and where it came from."""
        return {**policy_card(self.env, self.flight_state),
                "checkpoint": self.path.name,
                "flights_trained": self.flights_trained,
                "weights_version": self.weights_version,
                "networks": self.networks}


def combine(members: Sequence[PolicyCheckpoint]) -> PolicyCheckpoint:
    """`members` (in training order) flying as one: the last one's path, counts and training
    settings, with every earlier network in `ensemble_with`. `ValueError` if they were not
    trained to fly alike (the env's settings, the flight state)."""
    if not members:
        raise ValueError("an ensemble needs at least one network")
    last = members[-1]
    for m in members:
        if (m.env, m.flight_state) != (last.env, last.flight_state):
            raise ValueError(f"{m.path.name} was trained in {m.env} with"
                             f"{'' if m.flight_state else 'out'} the flight state, "
                             f"{last.path.name} in {last.env} with"
                             f"{'' if last.flight_state else 'out'} it: they cannot fly as one")
    earlier = tuple(w for m in members[:-1] for w in (*m.ensemble_with, m.weights))
    return replace(last, ensemble_with=earlier + last.ensemble_with)


def ensemble_members(path: str | Path, k: int) -> list[Path]:
    """Checkpoint (or policy snapshot) `path` and the k-1 networks saved before it in its
    run (`list_networks`), in training order; `CheckpointError` when it is not in a run's
    `checkpoints` or `policies` folder or has fewer before it."""
    path = Path(path)
    if k == 1:
        return [path]
    run = run_dir_of(path)
    if run is None:
        raise CheckpointError(f"{path} is not in a run's checkpoints or policies folder, so "
                              "it has no checkpoints before it")
    found = list_networks(run)
    resolved = [p.resolve() for p in found]
    if path.resolve() not in resolved:
        raise CheckpointError(f"no checkpoint {path}")
    i = resolved.index(path.resolve())
    if i < k - 1:
        raise CheckpointError(f"an ensemble of {k} needs {k - 1} networks saved before "
                              f"{path.name} in {run}; it has {i}")
    return found[i - k + 1:i + 1]


def export_ensemble(members: Sequence[str | Path], dst: str | Path) -> Path:
    """Write the policy file of `members` (checkpoints in training order) flying as one
    (`combine`): the last one's policy file (`export_policy`) plus `ensemble_with`, the
    earlier flying networks, oldest first. `load_policy` reads it back as that ensemble. Its
    `online` is the last network that flies (an average, `ema`, where the run kept one; the
    last of a run's several, `networks`); the rest are in `ensemble_with`."""
    combined = combine([load_policy(p) for p in members])
    part = {k: v for k, v in _policy_part(load_checkpoint(members[-1])).items() if k != "ema"}
    return save_checkpoint(dst, {
        **part, "online": _tensors(combined.weights),
        "ensemble_with": [_tensors(w) for w in combined.ensemble_with]})


def _tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {name: torch.from_numpy(a) for name, a in arrays.items()}


def load_policy(path: str | Path) -> PolicyCheckpoint:
    """The network that flies of a checkpoint or policy file (`ema`, the moving average of
    the value network, where the run kept one; else the value network, `online`), and its
    training camera, step limit and navigator climb; `CheckpointError` naming the file when
    it is missing, truncated, corrupt, does not fit `QNetwork`, or holds non-finite weights."""
    path = Path(path)
    state = load_checkpoint(path)
    key = "ema" if "ema" in state else "online"
    parts = split_members(state[key]) if isinstance(state[key], dict) else [state[key]]
    own = [_flying(path, key if len(parts) == 1 else f"{key} network {i}", part)
           for i, part in enumerate(parts)]  # a run of several networks: each
    weights = own[-1]
    earlier = state.get("ensemble_with", [])
    if not isinstance(earlier, list):
        raise CheckpointError(f"{path}: ensemble_with is a {type(earlier).__name__}, not a list")
    ensemble_with = (tuple(_flying(path, f"ensemble_with[{i}]", w) for i, w in enumerate(earlier))
                     + tuple(own[:-1]))
    if any(takes_flight_state(w) != takes_flight_state(weights) for w in ensemble_with):
        raise CheckpointError(f"{path}: its networks must all take the flight state, or none")
    try:
        env = PolicyEnv.of(state.get("config"))
    except ValueError as e:
        raise CheckpointError(f"{path}: config {e}") from None
    return PolicyCheckpoint(path=path, weights=weights, env=env,
                            flights_trained=_count(path, state, "flights"),
                            weights_version=_count(path, state, "weights_version"),
                            env_steps=_count(path, state, "env_steps"),
                            ensemble_with=ensemble_with)


def _flying(path: Path, key: str, flies: Any) -> dict[str, np.ndarray]:
    """A state dict that fits `QNetwork`, with finite weights, as named float32 arrays."""
    try:
        if not isinstance(flies, dict):
            raise TypeError(f"{key!r} is a {type(flies).__name__}, not a state dict")
        model = QNetwork.like(flies)
        model.load_state_dict(flies, strict=True)
    except Exception as e:  # RuntimeError for names/shapes, TypeError/AttributeError for junk
        first = str(e).strip().splitlines()
        detail = " ".join(line.strip() for line in first[:3])[:200]
        raise CheckpointError(f"{path}: network does not match QNetwork ({detail})") from None
    weights = named_arrays(model)
    bad = [name for name, a in weights.items() if not np.isfinite(a).all()]
    if bad:
        raise CheckpointError(f"{path}: non-finite weights in {', '.join(bad)}")
    return weights


def _count(path: Path, state: dict[str, Any], key: str) -> int:
    value = state.get(key, 0)
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise CheckpointError(f"{path}: {key} must be an int >= 0, got {value!r}")
    return value
