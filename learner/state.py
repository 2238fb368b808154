"""What a learner checkpoint holds, and how `--resume` puts it back (docs/design.md §3.5).

A checkpoint (`common.protocol.checkpoint`, the format) is made of the learner's `Saveable`
parts: the `Trainer` (networks, optimizer, update counts) and the `Ledger` (counters, each
actor's sequence), plus the weights version and the config. The file keeps the layout of
format 1: the networks and the optimizer at top level, every count in `counters`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common.config import TrainConfig
from common.protocol import checkpoint as ckpt
from learner.ledger import Ledger
from learner.trainer import Trainer

_TRAINER_COUNTS = ("updates", "target_syncs")


@dataclass(frozen=True)
class Saved:
    """Where a checkpoint went and what it holds (what the learner announces)."""

    path: Path
    flights: int
    env_steps: int
    weights_version: int


def save(run_dir: Path, flights: int, trainer: Trainer, ledger: Ledger,
         weights_version: int, cfg: TrainConfig) -> Saved:
    """Write `RUN_DIR/checkpoints/flights-NNNNNN.pt` for `flights` training flights.

    The trainer's state is copied under its lock (between two updates) and written after:
    training goes on while the file is written."""
    model = trainer.state_dict()
    books = ledger.state_dict()
    counters = {**books["counters"], "weights_version": weights_version,
                **{k: model.pop(k) for k in _TRAINER_COUNTS}}
    path = ckpt.save_checkpoint(ckpt.checkpoint_path(run_dir, flights), {
        "flights": flights, "env_steps": counters["env_steps"],
        "weights_version": weights_version, **model, "counters": counters,
        "actor_seq": books["actor_seq"], "config": cfg.to_dict()})
    return Saved(path, flights, counters["env_steps"], weights_version)


def restore(run_dir: Path, trainer: Trainer, ledger: Ledger) -> tuple[Path, int] | None:
    """Load the run's latest checkpoint into `trainer` and `ledger`; returns its path and
    weights version, or None when the run has no checkpoint. `CheckpointError` naming the
    file when it is unreadable, a policy file, or does not fit this network."""
    found = ckpt.list_checkpoints(run_dir)
    if not found:
        return None
    state = ckpt.resume_state(found[-1])
    counters = state["counters"]
    try:
        trainer.load_state_dict({**state, **{k: counters.get(k, 0) for k in _TRAINER_COUNTS}})
        ledger.load_state_dict(state)
    except (RuntimeError, ValueError, KeyError, TypeError) as e:
        raise ckpt.CheckpointError(f"{found[-1]}: does not match this learner ({e})") from None
    return found[-1], int(counters.get("weights_version", 0))
