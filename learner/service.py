"""The learner (SPEC §3): replay buffer, value and target networks, weights out, checkpoints.

Three threads. Transport threads only enqueue raw payloads (a bounded queue: when it is full
they block, which is backpressure all the way to the actors' BLOCK publishers). The ingest
thread validates each message (`common.wire`), accounts for every transition by its per-actor
sequence number, and feeds the replay. The training thread (`run`) trains at the configured
replay ratio and never faster: one update per `update_every` env steps (paper §III-F), counted
over all actors from when the replay first held `learning_starts` transitions.

Every transition an actor sent is either *received* (it arrived, valid) or *lost* (a sequence
gap: it never arrived, e.g. while this learner was down): sent = received + lost. Of the
received, those whose episode's earlier transitions were lost are *dropped* (their frame
stacks cannot be rebuilt); the rest are in the replay. Rejected messages are counted by
reason; their transitions then show up as a gap.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import keys, wire
from common.config import TrainConfig
from common.contracts import Closeable, Transport
from common.network import QNetwork, named_arrays
from learner import checkpoint as ckpt
from learner.losses import train_step
from learner.replay import ReplayBuffer, StaleEpisodeError
from learner.scalars import Scalars

log = logging.getLogger("quadnav.learner")

STATS_FILE = "learner_stats.json"
STATS_PERIOD_S = 1.0
"""How often `learner_stats.json` is rewritten (issue 3 asks for at least every 5 s)."""
INBOX_SIZE = 512
"""Messages waiting for the ingest thread (~100 KB each) before transport threads block."""
BEHIND_WARNING = 20
"""Updates the training thread may lag behind the replay ratio before it says so."""
REPUBLISH_S = 0.5
"""With `pace_actors`, an idle learner republishes (at most this often) when actors may go on."""


@dataclass
class Counters:
    """What the learner counts; saved in checkpoints and continued by `--resume`."""

    env_steps: int = 0
    """Valid transitions received from all actors (one per env step)."""
    flights: int = 0
    """Training flights (episodes) that ended: goal, collision or step limit."""
    updates: int = 0
    weights_version: int = 0
    transitions_received: int = 0
    transitions_lost: int = 0
    transitions_dropped: int = 0
    messages_rejected: int = 0
    trainable_steps: int = 0
    """Env steps received while the replay held >= learning_starts: the ratio's clock."""
    target_syncs: int = 0


@dataclass
class ActorTrack:
    """Per-actor bookkeeping: where its sequence is, and what it last reported."""

    next_seq: int = 0
    episode: int = -1
    chain_open: bool = False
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


@dataclass
class _Metrics:
    loss: float = float("nan")
    q_mean: float = float("nan")
    returns: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100))


class WeightsPublisher:
    """Publishes the newest weights from its own thread (named as Acme names such parts).

    A BLOCK publish can wait up to Zenoh's 5 s congestion limit when an actor is cut off;
    here that never stalls training, and versions made meanwhile coalesce to the newest.
    Late joiners get `latest` from the learner's queryable.
    """

    def __init__(self, transport: Transport, key: str) -> None:
        self.transport, self.key = transport, key
        self.latest: bytes | None = None
        self._pending: bytes | None = None
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._loop, name="weights", daemon=True)
        self._thread.start()

    def submit(self, payload: bytes) -> None:
        with self._cond:
            self.latest = self._pending = payload
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closed)
                if self._closed:
                    return
                payload, self._pending = self._pending, None
            try:
                self.transport.publish(self.key, payload, block=True)
            except Exception as e:  # never let the transport kill the publisher thread
                log.warning("weights publish failed: %s", e)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=10)


class Learner:
    """See the module docstring. `start()`, then `run(stop)`, then `close()`."""

    def __init__(self, cfg: TrainConfig, transport: Transport, run_dir: str | Path, *,
                 namespace: str = keys.DEFAULT_NAMESPACE, resume: bool = False,
                 seed: int = 0) -> None:
        self.cfg, self.transport, self.ns = cfg, transport, keys.check_namespace(namespace)
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(seed)
        self.online, self.target = QNetwork(), QNetwork()
        self.target.load_state_dict(self.online.state_dict())
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr)
        self.replay = ReplayBuffer(cfg.replay_capacity, n_step=cfg.n_step, gamma=cfg.gamma,
                                   seed=seed)
        self.counters = Counters()
        self.actors: dict[int, ActorTrack] = {}
        self.alive: set[int] = set()
        self.rejected = collections.Counter()
        self.metrics = _Metrics()
        self._lock = threading.Lock()  # counters, actors, alive, rejected
        self._model_lock = threading.Lock()  # networks and optimizer (train vs checkpoint)
        self._inbox: queue.Queue[tuple[str, bytes] | None] = queue.Queue(INBOX_SIZE)
        self._work = threading.Event()  # set by ingest when there may be something to do
        self._weights = WeightsPublisher(transport, keys.weights(self.ns))
        self.scalars = Scalars(self.run_dir / "tensorboard")
        self._rates: collections.deque[tuple[float, int, int]] = collections.deque(maxlen=64)
        self._handles: list[Closeable] = []
        self._ingest_thread = threading.Thread(target=self._ingest_loop, name="ingest",
                                               daemon=True)
        self._started_at = time.monotonic()
        self._last_warning = 0.0
        self._allowed_published, self._published_at = 0, 0.0
        self.finished = False
        if resume:
            self._restore()

    # --- life cycle ----------------------------------------------------------------------

    def start(self) -> None:
        t, ns = self.transport, self.ns
        self._ingest_thread.start()
        self._publish_weights()
        # Subscribers before the queryable: declarations reach a peer in order, so an actor
        # that got its first weights from the queryable already routes transitions to us.
        self._handles += [
            t.subscribe(keys.all_transitions(ns), self._enqueue),
            t.subscribe(keys.all_episodes(ns), self._enqueue),
            t.subscribe(keys.eval_reports(ns), self._on_eval_report),
            t.serve(keys.weights_latest(ns), lambda: self._weights.latest),
            t.watch_tokens(keys.all_alive_actors(ns), self._on_join, self._on_leave),
            t.declare_token(keys.alive_learner(ns)),
        ]
        log.info("learner up: namespace %r, run dir %s, %d env steps, %d flights so far",
                 ns, self.run_dir, self.counters.env_steps, self.counters.flights)

    def run(self, stop: threading.Event) -> None:
        """Train until `stop` is set or the preset's flights are done."""
        next_stats = 0.0
        while not stop.is_set():
            trained = self._maybe_train()
            self._maybe_sync_target()
            if time.monotonic() >= next_stats:
                self.write_stats()
                next_stats = time.monotonic() + STATS_PERIOD_S
            if self.counters.flights >= self.cfg.flights:
                log.info("%d training flights done", self.counters.flights)
                self.finished = True
                break
            if not trained:
                self._maybe_release_actors()
                self._work.wait(0.05)
                self._work.clear()

    def close(self) -> None:
        """Final checkpoint (SIGINT/SIGTERM or done), stats, and release the transport."""
        for h in reversed(self._handles):
            h.close()
        self._handles.clear()
        self._weights.close()
        if self._ingest_thread.is_alive():
            self._inbox.put(None)
            self._ingest_thread.join(timeout=10)
        self.save_checkpoint(self.counters.flights)
        self.write_stats()
        self.scalars.close()

    # --- ingest --------------------------------------------------------------------------

    def _enqueue(self, key: str, payload: bytes) -> None:
        self._inbox.put((key, payload))  # blocks when full: backpressure, never a silent drop

    def _ingest_loop(self) -> None:
        while (item := self._inbox.get()) is not None:
            key, payload = item
            try:
                actor = keys.actor_id_from_key(key)
                if key == keys.transitions(self.ns, actor):
                    self._ingest_batch(actor, wire.decode_transitions(payload))
                else:
                    self._ingest_episode(actor, wire.decode_episode(payload))
            except (wire.WireError, ValueError) as e:
                self._reject(getattr(e, "reason", "key"), key, e)
            self._work.set()

    def _reject(self, reason: str, key: str, error: Exception) -> None:
        with self._lock:
            self.counters.messages_rejected += 1
            self.rejected[reason] += 1
            count = self.rejected[reason]
        if count <= 5 or count % 1000 == 0:  # rate-limited
            log.warning("rejected message on %s (%s, %d so far): %s", key, reason, count, error)

    def _ingest_batch(self, actor: int, batch: wire.TransitionBatch) -> None:
        if batch.actor != actor:
            raise wire.WireError("value", f"batch of actor {batch.actor} on {actor}'s key")
        n = len(batch)
        with self._lock:
            track = self.actors.setdefault(actor, ActorTrack())
            if batch.seq < track.next_seq:  # the actor process restarted: a new sequence
                log.info("actor %d restarted its sequence (%d < %d)", actor, batch.seq,
                         track.next_seq)
                track.next_seq, track.chain_open = 0, False
            gap = batch.seq - track.next_seq
            if gap:
                track.lost += gap
                self.counters.transitions_lost += gap
                track.chain_open = False
                gaps = track.gaps = track.gaps + 1
                if gaps <= 5 or gaps % 100 == 0:  # rate-limited
                    log.warning("actor %d: %d transitions lost (got seq %d, expected %d; "
                                "gap %d)", actor, gap, batch.seq, track.next_seq, gaps)
            track.next_seq = batch.seq + n
            track.received += n
            self.counters.transitions_received += n
            self.counters.env_steps += n
            milestone = None
            if batch.done:
                self.counters.flights += 1
                if self.counters.flights % self.cfg.checkpoint_every == 0:
                    milestone = self.counters.flights
            usable = batch.first_frame is not None or (track.chain_open
                                                         and track.episode == batch.episode)
            if usable:
                track.episode, track.chain_open = batch.episode, not batch.done
        if milestone is not None:  # exactly every checkpoint_every flights (paper §IV-A)
            self.save_checkpoint(milestone)
        if not usable:
            self.replay.discard_episode(actor)
            self._count_dropped(track, n)
            return
        if batch.first_frame is not None:
            self.replay.start_episode(actor, batch.first_frame)
        for i in range(n):
            try:
                self.replay.add(actor, int(batch.actions[i]), float(batch.rewards[i]),
                                batch.frames[i], bool(batch.terminated[i]),
                                bool(batch.truncated[i]))
            except StaleEpisodeError:  # the actor stalled longer than the frame ring holds
                with self._lock:
                    track.chain_open = False
                self._count_dropped(track, n - i)
                return
        if len(self.replay) >= self.cfg.learning_starts:
            with self._lock:
                self.counters.trainable_steps += n

    def _count_dropped(self, track: ActorTrack, n: int) -> None:
        with self._lock:
            track.dropped += n
            self.counters.transitions_dropped += n

    def _ingest_episode(self, actor: int, summary: wire.EpisodeSummary) -> None:
        if summary.actor != actor:
            raise wire.WireError("value", f"summary of actor {summary.actor} on {actor}'s key")
        with self._lock:
            track = self.actors.setdefault(actor, ActorTrack())
            track.episodes_reported += 1
            track.transitions_sent_reported = summary.transitions_sent
            track.weights_version = summary.weights_version
            track.steps_per_s = summary.steps_per_s
            track.last_return = summary.episode_return
            track.epsilon = summary.epsilon
            track.weights_rejected = summary.weights_rejected
            self.metrics.returns.append(summary.episode_return)
            step = self.counters.env_steps
        self.scalars.add("actor/episode_return", summary.episode_return, step)
        self.scalars.add("actor/episode_steps", summary.steps, step)
        self.scalars.add("actor/steps_per_s", summary.steps_per_s, step)

    def _on_eval_report(self, key: str, payload: bytes) -> None:
        """The evaluator's results, as `eval/` curves over training flights (paper Fig. 3-4)."""
        try:
            report = wire.decode_eval_report(payload)
        except wire.WireError as e:
            self._reject(e.reason, key, e)
            return
        for name in ("collision_rate", "success_rate", "timeout_rate", "reward_per_step_mean"):
            if name in report.metrics:
                self.scalars.add(f"eval/{name}", report.metrics[name], report.flights_trained)

    def _on_join(self, key: str) -> None:
        actor = keys.actor_id_from_key(key)
        with self._lock:
            self.alive.add(actor)
        log.info("actor %d joined (%d alive)", actor, len(self.alive))

    def _on_leave(self, key: str) -> None:
        actor = keys.actor_id_from_key(key)
        with self._lock:
            self.alive.discard(actor)
        log.info("actor %d left (%d alive)", actor, len(self.alive))

    # --- training ------------------------------------------------------------------------

    def updates_due(self) -> int:
        """Updates the replay ratio allows now, minus those done."""
        with self._lock:
            return self.counters.trainable_steps // self.cfg.update_every - self.counters.updates

    def _maybe_train(self) -> bool:
        due = self.updates_due()
        if due <= 0 or len(self.replay) < self.cfg.learning_starts:
            return False
        if due > BEHIND_WARNING and time.monotonic() - self._last_warning > 10:
            self._last_warning = time.monotonic()
            log.warning("training is %d updates behind the replay ratio (1 per %d env steps)",
                        due, self.cfg.update_every)
        batch = self.replay.sample(self.cfg.batch_size)
        with self._model_lock:
            out = train_step(self.online, self.target, self.optimizer, batch, self.cfg)
        self.metrics.loss, self.metrics.q_mean = out["loss"], out["q_mean"]
        with self._lock:
            self.counters.updates += 1
            updates, step = self.counters.updates, self.counters.env_steps
        self.scalars.add("train/loss", out["loss"], step)
        self.scalars.add("train/q_mean", out["q_mean"], step)
        self.scalars.add("train/epsilon", self.epsilon(), step)
        if updates % self.cfg.publish_every == 0:
            self._publish_weights()
        return True

    def _maybe_sync_target(self) -> None:
        """Copy the value network into the target every `target_every` env steps (§III-F)."""
        syncs = self.counters.env_steps // self.cfg.target_every
        if syncs > self.counters.target_syncs:
            with self._model_lock:
                self.target.load_state_dict(self.online.state_dict())
                self.counters.target_syncs = syncs

    def epsilon(self) -> float:
        return self.cfg.epsilon(self.counters.env_steps)

    def env_steps_allowed(self) -> int:
        """The cluster's env-step count beyond which training would be more than
        `2 * publish_every` updates behind the ratio (`pace_actors`; else no limit)."""
        if not self.cfg.pace_actors:
            return wire.MAX_INT
        missing = max(0, self.cfg.learning_starts - len(self.replay))
        lag = 2 * self.cfg.publish_every
        with self._lock:
            c = self.counters
            return (c.env_steps + missing + (c.updates + lag) * self.cfg.update_every
                    - c.trainable_steps)

    def _maybe_release_actors(self) -> None:
        """Idle with `pace_actors`: if actors may now take more steps than the last weights
        said (learning has not started, or training caught up), tell them (rate-limited)."""
        if (self.cfg.pace_actors and self.env_steps_allowed() > self._allowed_published
                and time.monotonic() - self._published_at >= REPUBLISH_S):
            self._publish_weights()

    def _publish_weights(self) -> None:
        allowed = self.env_steps_allowed()
        with self._lock:
            self.counters.weights_version += 1
            version, env_steps = self.counters.weights_version, self.counters.env_steps
        msg = wire.Weights(version=version, tensors=named_arrays(self.online), env_steps=env_steps,
                           epsilon=self.epsilon(), env_steps_allowed=allowed)
        self._allowed_published, self._published_at = allowed, time.monotonic()
        self._weights.submit(wire.encode(msg))

    # --- checkpoints and stats -----------------------------------------------------------

    def save_checkpoint(self, flights: int) -> Path:
        """Write `flights-NNNNNN.pt` (called by the ingest thread at each milestone, so none
        is skipped however fast flights end, and by `close`)."""
        with self._model_lock:  # a consistent network/optimizer state
            with self._lock:
                counters = dataclasses.asdict(self.counters)
                actor_seq = {str(a): t.next_seq for a, t in self.actors.items()}
            path = ckpt.save_checkpoint(ckpt.checkpoint_path(self.run_dir, flights), {
                "flights": flights, "env_steps": counters["env_steps"],
                "weights_version": counters["weights_version"],
                "online": self.online.state_dict(), "target": self.target.state_dict(),
                "optimizer": self.optimizer.state_dict(), "counters": counters,
                "actor_seq": actor_seq, "config": self.cfg.to_dict()})
        log.info("checkpoint %s (%d env steps, weights v%d)", path, counters["env_steps"],
                 counters["weights_version"])
        announce = wire.CheckpointAnnouncement(path=str(path.resolve()), flights=flights,
                                               env_steps=counters["env_steps"],
                                               weights_version=counters["weights_version"])
        try:
            self.transport.publish(keys.checkpoints(self.ns), wire.encode(announce), block=True)
        except Exception as e:  # the transport may already be closed at shutdown
            log.debug("checkpoint announcement not sent: %s", e)
        return path

    def _restore(self) -> None:
        found = ckpt.list_checkpoints(self.run_dir)
        if not found:
            log.warning("--resume: no checkpoint in %s, starting a new run", self.run_dir)
            return
        state = ckpt.resume_state(found[-1])
        try:
            self.online.load_state_dict(state["online"])
            self.target.load_state_dict(state["target"])
            self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise ckpt.CheckpointError(f"{found[-1]}: does not match this network ({e})") from None
        known = {f.name for f in dataclasses.fields(Counters)}
        self.counters = Counters(**{k: int(v) for k, v in state["counters"].items()
                                    if k in known})
        self.actors = {int(a): ActorTrack(next_seq=int(s))
                       for a, s in state.get("actor_seq", {}).items()}
        log.info("resumed from %s: %d flights, %d env steps, %d updates, weights v%d",
                 found[-1], self.counters.flights, self.counters.env_steps,
                 self.counters.updates, self.counters.weights_version)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            c = dataclasses.asdict(self.counters)
            actors = {str(a): dataclasses.asdict(t) for a, t in sorted(self.actors.items())}
            alive = sorted(self.alive)
            rejected = dict(self.rejected)
        now = time.monotonic()
        elapsed = max(now - self._started_at, 1e-9)
        self._rates.append((now, c["env_steps"], c["updates"]))
        while len(self._rates) > 2 and now - self._rates[0][0] > 30:  # a 30 s window
            self._rates.popleft()
        t0, steps0, updates0 = self._rates[0]
        span = now - t0
        env_rate = (c["env_steps"] - steps0) / span if span > 0 else 0.0
        update_rate = (c["updates"] - updates0) / span if span > 0 else 0.0
        returns = list(self.metrics.returns)
        return {**c, "actors_alive": len(alive), "actors_alive_ids": alive, "actors": actors,
                "rejected_by_reason": rejected, "replay_size": len(self.replay),
                "updates_behind": max(0, c["trainable_steps"] // self.cfg.update_every
                                      - c["updates"]),
                "epsilon": self.epsilon(), "loss": _finite(self.metrics.loss),
                "q_mean": _finite(self.metrics.q_mean),
                "episode_return_mean": float(np.mean(returns)) if returns else None,
                "env_steps_per_s": round(env_rate, 2), "updates_per_s": round(update_rate, 3),
                "uptime_s": round(elapsed, 1), "finished": self.finished, "pid": os.getpid(),
                "time": time.time()}

    def write_stats(self) -> None:
        """Atomically rewrite `RUN_DIR/learner_stats.json`, and log its rates as scalars."""
        stats = self.stats()
        path = self.run_dir / STATS_FILE
        tmp = path.with_name(f".{STATS_FILE}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(stats, indent=1))
        os.replace(tmp, path)
        step = stats["env_steps"]
        for tag, name in (("train/env_steps_per_s", "env_steps_per_s"),
                          ("train/updates_per_s", "updates_per_s"),
                          ("train/replay_size", "replay_size"),
                          ("transport/transitions_received", "transitions_received"),
                          ("transport/transitions_lost", "transitions_lost"),
                          ("transport/transitions_dropped", "transitions_dropped"),
                          ("transport/messages_rejected", "messages_rejected")):
            self.scalars.add(tag, stats[name], step)


def _finite(x: float) -> float | None:
    return x if np.isfinite(x) else None
