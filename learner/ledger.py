"""The learner's account of every transition and of its actors (docs/design.md §3.4).

Every transition an actor sent is either *received* (it arrived, valid) or *lost* (a gap in
the actor's sequence numbers: it never arrived, for example while this learner was down):
sent = received + lost. Of the received, those whose episode's earlier transitions were lost
cannot have their frame stacks rebuilt; they are *dropped*. The rest go into the replay.
Rejected messages are counted by reason; their transitions then show up as a gap.

`Ledger.accept` decides what a batch is, and does nothing else: no replay, no logging, no
checkpoint. The learner acts on the `Verdict`. The ledger has its own lock because the
ingest thread, the transport threads and the stats writer all use it.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from dataclasses import dataclass
from typing import Any

from common.protocol import wire


@dataclass
class Counters:
    """What the ledger counts; saved in checkpoints and continued by `--resume`."""

    env_steps: int = 0
    """Valid transitions received from all actors (one per env step)."""
    flights: int = 0
    """Training flights (episodes) that ended: goal, collision or step limit."""
    transitions_received: int = 0
    transitions_lost: int = 0
    transitions_dropped: int = 0
    messages_rejected: int = 0
    trainable_steps: int = 0
    """Env steps received while the replay held >= learning_starts: the replay ratio's clock."""


@dataclass
class ActorTrack:
    """One actor: where its sequence is, and what it last reported."""

    next_seq: int = 0
    episode: int = -1
    chain_open: bool = False
    """Whether the actor's current episode is whole so far (its stacks can be rebuilt)."""
    received: int = 0
    lost: int = 0
    gaps: int = 0
    dropped: int = 0
    episodes_reported: int = 0
    transitions_sent_reported: int = 0
    weights_version: int = -1
    steps_per_s: float = 0.0
    last_return: float = 0.0
    epsilon: float = 0.0
    weights_rejected: int = 0
    """Malformed weights messages the actor reports having dropped."""
    flying_version: int = -1
    """The weights version its newest batch was flown with (its policy lag's measure)."""


@dataclass(frozen=True)
class Verdict:
    """What one accepted batch is."""

    usable: bool
    """Its stacks can be rebuilt: it goes into the replay."""
    lost: int
    """Transitions of this actor that this batch shows never arrived (0: no gap)."""
    restarted: bool
    """The actor numbered from 0 again: its process restarted."""
    milestone: int | None
    """The flight count, when this batch ended a flight that completes `checkpoint_every`."""
    flight: int | None = None
    """The flight count, when this batch ended a flight."""


class Ledger:
    """Counts transitions, flights, rejections, and tracks each actor and who is alive."""

    def __init__(self, checkpoint_every: int) -> None:
        self.checkpoint_every = checkpoint_every
        self.counters = Counters()
        self.actors: dict[int, ActorTrack] = {}
        self.alive: set[int] = set()
        self.rejected: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def accept(self, batch: wire.TransitionBatch) -> Verdict:
        """Account for `batch` (checked by the wire decoder) and say what it is."""
        n, c = len(batch), self.counters
        with self._lock:
            track = self.actors.setdefault(batch.actor, ActorTrack())
            restarted = batch.seq < track.next_seq
            if restarted:  # a new process numbers from 0: a new sequence
                track.next_seq, track.chain_open = 0, False
            gap = batch.seq - track.next_seq
            if gap:
                track.lost += gap
                c.transitions_lost += gap
                track.gaps += 1
                track.chain_open = False
            track.next_seq = batch.seq + n
            track.flying_version = batch.weights_version
            track.received += n
            c.transitions_received += n
            c.env_steps += n
            milestone = flight = None
            if batch.done:
                c.flights = flight = c.flights + 1
                if c.flights % self.checkpoint_every == 0:
                    milestone = c.flights
            usable = batch.first_frame is not None or (
                track.chain_open and track.episode == batch.episode)
            if usable:
                track.episode, track.chain_open = batch.episode, not batch.done
        return Verdict(usable=usable, lost=gap, restarted=restarted, milestone=milestone,
                       flight=flight)

    def drop(self, actor: int, n: int) -> None:
        """`n` received transitions of `actor` could not be stored; its episode is broken."""
        with self._lock:
            track = self.actors.setdefault(actor, ActorTrack())
            track.dropped += n
            track.chain_open = False
            self.counters.transitions_dropped += n

    def count_trainable(self, n: int) -> None:
        """`n` stored env steps count on the replay ratio's clock."""
        with self._lock:
            self.counters.trainable_steps += n

    def report(self, summary: wire.EpisodeSummary) -> None:
        """An actor's summary of an episode it finished."""
        with self._lock:
            track = self.actors.setdefault(summary.actor, ActorTrack())
            track.episodes_reported += 1
            track.transitions_sent_reported = summary.transitions_sent
            track.weights_version = summary.weights_version
            track.steps_per_s = summary.steps_per_s
            track.last_return = summary.episode_return
            track.epsilon = summary.epsilon
            track.weights_rejected = summary.weights_rejected

    def reject(self, reason: str) -> int:
        """A malformed message, for `reason`; returns how many so far for that reason."""
        with self._lock:
            self.counters.messages_rejected += 1
            self.rejected[reason] += 1
            return self.rejected[reason]

    def join(self, actor: int) -> int:
        """`actor`'s liveliness token appeared; returns how many are alive."""
        with self._lock:
            self.alive.add(actor)
            return len(self.alive)

    def leave(self, actor: int) -> int:
        with self._lock:
            self.alive.discard(actor)
            return len(self.alive)

    def alive_ids(self) -> tuple[int, ...]:
        """The ids of the actors alive, increasing: their order gives each its rank."""
        with self._lock:
            return tuple(sorted(self.alive))

    def snapshot(self) -> dict[str, Any]:
        """The counters and the per-actor details, consistent with each other (for stats)."""
        with self._lock:
            return {**dataclasses.asdict(self.counters),
                    "actors_alive": len(self.alive), "actors_alive_ids": sorted(self.alive),
                    "actors": {str(a): dataclasses.asdict(t)
                               for a, t in sorted(self.actors.items())},
                    "rejected_by_reason": dict(self.rejected)}

    # --- Saveable

    def state_dict(self) -> dict[str, Any]:
        """The counters and where each actor's sequence is (what `--resume` continues)."""
        with self._lock:
            return {"counters": dataclasses.asdict(self.counters),
                    "actor_seq": {str(a): t.next_seq for a, t in self.actors.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        known = {f.name for f in dataclasses.fields(Counters)}
        with self._lock:
            self.counters = Counters(**{k: int(v) for k, v in state["counters"].items()
                                        if k in known})
            self.actors = {int(a): ActorTrack(next_seq=int(s))
                           for a, s in state.get("actor_seq", {}).items()}
