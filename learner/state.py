"""What a learner checkpoint holds, and how `--resume` puts it back (docs/design.md §3.5).

A checkpoint (`common.protocol.checkpoint`, the format) is made of the learner's `Saveable`
parts: the `Trainer` (networks, optimizer, update counts) and the `Ledger` (counters, each
actor's sequence), plus the weights version and the config. The file keeps the layout of
format 1: the networks and the optimizer at top level, every count in `counters`.

With a `ReplayBuffer`, the buffer goes into its own file next to it (`replay/`), written
first, and the checkpoint names it; the previous checkpoint's replay is then deleted. With
`keep_checkpoints`, checkpoints older than the latest that many are deleted too. `save`
must run on the thread that writes the buffer (the learner's ingest thread): its arrays are
written as they are, not copied, so training (which only samples) never waits for the file.
"""

from __future__ import annotations

import logging
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from common.config import TrainConfig
from common.protocol import checkpoint as ckpt
from learner.ledger import Ledger
from learner.replay import ReplayBuffer
from learner.trainer import Trainer

log = logging.getLogger("quadnav.learner")

_TRAINER_COUNTS = ("updates", "target_syncs", "resets")


@dataclass(frozen=True)
class Saved:
    """Where a checkpoint went and what it holds (what the learner announces)."""

    path: Path
    flights: int
    env_steps: int
    weights_version: int
    replay_size: int | None = None
    """Transitions in the replay saved with it (None: none saved)."""
    seconds: float = 0.0
    """How long the save took."""


def save(run_dir: Path, flights: int, trainer: Trainer, ledger: Ledger,
         weights_version: int, cfg: TrainConfig, replay: ReplayBuffer | None = None) -> Saved:
    """Write `RUN_DIR/checkpoints/flights-NNNNNN.pt` for `flights` training flights (and,
    given `replay`, `RUN_DIR/replay/flights-NNNNNN.pt` before it).

    The trainer's state is copied under its lock (between two updates) and written after:
    training goes on while the files are written."""
    began = time.monotonic()
    model = trainer.state_dict()
    books = ledger.state_dict()
    counters = {**books["counters"], "weights_version": weights_version,
                **{k: model.pop(k) for k in _TRAINER_COUNTS}}
    extra, replay_size = {}, None
    if replay is not None:
        replay_id, file = uuid.uuid4().hex, ckpt.replay_path(run_dir, flights)
        replay_size = len(replay)
        ckpt.save_replay(file, replay.state_dict(copy=False), replay_id)
        extra["replay"] = {"file": str(file.relative_to(run_dir)), "id": replay_id}
    path = ckpt.save_checkpoint(ckpt.checkpoint_path(run_dir, flights), {
        "flights": flights, "env_steps": counters["env_steps"],
        "weights_version": weights_version, **model, "counters": counters,
        "actor_seq": books["actor_seq"], "config": cfg.to_dict(), **extra})
    if replay is not None:
        for old in ckpt.replay_dir(run_dir).glob("*.pt"):
            if old.name != path.name:
                old.unlink(missing_ok=True)
    if cfg.keep_checkpoints:
        for old in ckpt.list_checkpoints(run_dir)[:-cfg.keep_checkpoints]:
            if old != path:
                old.unlink(missing_ok=True)
    return Saved(path, flights, counters["env_steps"], weights_version, replay_size,
                 time.monotonic() - began)


def save_policy(run_dir: Path, flights: int, trainer: Trainer, env_steps: int,
                weights_version: int, cfg: TrainConfig) -> Saved:
    """Write the policy snapshot `RUN_DIR/policies/flights-NNNNNN.pt`: what a policy file
    holds (`common.protocol.checkpoint.export_policy`), copied between two updates; no
    optimizer and no replay, so it takes milliseconds, not a checkpoint's seconds."""
    began = time.monotonic()
    path = ckpt.save_checkpoint(ckpt.policy_path(run_dir, flights), {
        "flights": flights, "env_steps": env_steps, "weights_version": weights_version,
        **trainer.policy_state_dict(), "config": cfg.to_dict()})
    return Saved(path, flights, env_steps, weights_version, seconds=time.monotonic() - began)


def restore(run_dir: Path, trainer: Trainer, ledger: Ledger,
            replay: ReplayBuffer | None = None) -> tuple[Path, int] | None:
    """Load the run's latest checkpoint into `trainer` and `ledger` (and, given `replay`, the
    replay saved with it, if any); returns its path and weights version, or None when the
    run has no checkpoint. `CheckpointError` naming the file when it is unreadable, a policy
    file, or does not fit this network. A replay that cannot be used is a warning: training
    goes on with an empty one."""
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
    if replay is not None:
        _restore_replay(run_dir, found[-1], state.get("replay"), replay)
    return found[-1], int(counters.get("weights_version", 0))


def _restore_replay(run_dir: Path, path: Path, saved: dict | None,
                    replay: ReplayBuffer) -> None:
    if not saved:
        log.warning("%s was saved without its replay: starting with an empty replay", path)
        return
    try:
        replay.load_state_dict(ckpt.load_replay(Path(run_dir) / saved["file"], saved["id"]))
    except (ckpt.CheckpointError, ValueError, KeyError, TypeError) as e:
        log.warning("%s: its replay cannot be used (%s): starting with an empty replay",
                    path, e)
        return
    log.info("replay restored: %d transitions", len(replay))
