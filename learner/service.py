"""The learner (docs/design.md §3.5): its threads, and how its parts are wired together.

Three threads. Transport threads decode and check each message (`common.protocol.routes`)
and put it on a bounded inbox; when the inbox is full they block, which is backpressure all
the way to the actors' BLOCK publishers. The ingest thread accounts for every transition
(`learner.ledger`) and feeds the replay (`learner.replay`). The training thread (`run`)
trains at the replay ratio and never faster (`common.schedule.ReplayRatio`), copies the
target network (`learner.trainer`) and publishes weights (`learner.publisher`).

Checkpoints (`learner.state`) are written every `checkpoint_every` training flights by the
ingest thread, at the flight that completes them (so none is skipped however fast flights
end), and once more by `close`. Stats and curves are `learner.stats`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

from common.config import TrainConfig
from common.contracts import Closeable, Transport
from common.protocol import routes, wire
from common.runtime import RateLimitedLog
from common.schedule import ReplayRatio, cluster_epsilon
from learner import state
from learner.ledger import Ledger
from learner.publisher import WeightsPublisher
from learner.replay import ReplayBuffer, StaleEpisodeError
from learner.stats import STATS_PERIOD_S, LearnerStats
from learner.trainer import Trainer

log = logging.getLogger("quadnav.learner")

INBOX_SIZE = 512
"""Messages waiting for the ingest thread (~100 KB each) before transport threads block."""
BEHIND_WARNING = 20
"""Updates the training thread may lag behind the replay ratio before it says so."""


class Learner:
    """A `common.contracts.Role`: `start()`, then `run(stop)`, then `close()`."""

    def __init__(self, cfg: TrainConfig, transport: Transport, run_dir: str | Path, *,
                 namespace: str = routes.DEFAULT_NAMESPACE, resume: bool = False,
                 seed: int = 0) -> None:
        self.cfg, self.transport = cfg, transport
        self.ns = routes.check_namespace(namespace)
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ratio = ReplayRatio.of(cfg)
        self.trainer = Trainer(cfg, seed)
        self.replay = ReplayBuffer(cfg.replay_capacity, n_step=cfg.n_step, gamma=cfg.gamma,
                                   seed=seed)
        self.ledger = Ledger(cfg.checkpoint_every)
        self.stats_out = LearnerStats(self.run_dir)
        version = self._restore() if resume else 0
        self.weights = WeightsPublisher(transport, self.ns, version)
        self.finished = False
        self._log = RateLimitedLog(log)
        self._inbox: queue.Queue[wire.TransitionBatch | wire.EpisodeSummary | None] = (
            queue.Queue(INBOX_SIZE))
        self._work = threading.Event()  # set by ingest when there may be something to do
        self._ingest_thread = threading.Thread(target=self._ingest_loop, name="ingest",
                                               daemon=True)
        self._handles: list[Closeable] = []

    # --- life cycle ----------------------------------------------------------------------

    def start(self) -> None:
        t, ns = self.transport, self.ns
        self._ingest_thread.start()
        self._publish_weights()  # version 1 (or the resumed count + 1) before the queryable
        # Subscribers before the queryable: declarations reach a peer in order, so an actor
        # that got its first weights from the queryable already routes transitions to us.
        self._handles += [
            routes.TRANSITIONS.subscribe(t, ns, self._inbox.put, self._reject),
            routes.EPISODES.subscribe(t, ns, self._inbox.put, self._reject),
            routes.EVAL_REPORTS.subscribe(t, ns, self.stats_out.on_eval_report, self._reject),
            routes.WEIGHTS_LATEST.serve_latest(t, ns, self.weights),
            routes.ALIVE_ACTOR.watch(t, ns, self._on_join, self._on_leave),
            routes.ALIVE_LEARNER.declare(t, ns),
        ]
        c = self.ledger.counters
        log.info("learner up: namespace %r, run dir %s, %d env steps, %d flights so far",
                 ns, self.run_dir, c.env_steps, c.flights)

    def run(self, stop: threading.Event) -> None:
        """Train until `stop` is set or the preset's flights are done."""
        next_stats = 0.0
        while not stop.is_set():
            trained = self._maybe_train()
            self.trainer.sync_target(self.ledger.counters.env_steps)
            if time.monotonic() >= next_stats:
                self.write_stats()
                next_stats = time.monotonic() + STATS_PERIOD_S
            if self.ledger.counters.flights >= self.cfg.flights:
                log.info("%d training flights done", self.ledger.counters.flights)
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
        self.weights.close()
        if self._ingest_thread.is_alive():
            self._inbox.put(None)
            self._ingest_thread.join(timeout=10)
        self.save_checkpoint(self.ledger.counters.flights)
        self.write_stats()
        self.stats_out.close()

    # --- ingest (the ingest thread) ------------------------------------------------------

    def _ingest_loop(self) -> None:
        while (msg := self._inbox.get()) is not None:
            if isinstance(msg, wire.TransitionBatch):
                self._ingest_batch(msg)
            else:
                self.ledger.report(msg)
                self.stats_out.on_episode(msg, self.ledger.counters.env_steps)
            self._work.set()

    def _ingest_batch(self, batch: wire.TransitionBatch) -> None:
        actor, n = batch.actor, len(batch)
        verdict = self.ledger.accept(batch)
        if verdict.restarted:
            log.info("actor %d restarted its sequence at %d", actor, batch.seq)
        if verdict.lost:
            self._log.warning(f"gap {actor}", "actor %d: %d transitions lost (got seq %d)",
                              actor, verdict.lost, batch.seq)
        if verdict.milestone is not None:  # exactly every checkpoint_every flights
            self.save_checkpoint(verdict.milestone)
        if not verdict.usable:
            self.replay.discard_episode(actor)
            self.ledger.drop(actor, n)
            return
        if batch.first_frame is not None:
            self.replay.start_episode(actor, batch.first_frame)
        for i in range(n):
            try:
                self.replay.add(actor, int(batch.actions[i]), float(batch.rewards[i]),
                                batch.frames[i], bool(batch.terminated[i]),
                                bool(batch.truncated[i]))
            except StaleEpisodeError:  # the actor stalled longer than the frame ring holds
                self.ledger.drop(actor, n - i)
                return
        if self.ratio.is_trainable(len(self.replay)):
            self.ledger.count_trainable(n)

    def _reject(self, rejected: routes.Rejected) -> None:
        """A transport thread's malformed message: counted by reason, logged rate-limited."""
        count = self.ledger.reject(rejected.reason)
        self._log.warning(f"reject {rejected.reason}", "rejected message on %s (%s, %d so "
                          "far): %s", rejected.key, rejected.reason, count, rejected.error)

    def _on_join(self, actor: int) -> None:
        log.info("actor %d joined (%d alive)", actor, self.ledger.join(actor))

    def _on_leave(self, actor: int) -> None:
        log.info("actor %d left (%d alive)", actor, self.ledger.leave(actor))

    # --- training (the training thread) --------------------------------------------------

    def updates_due(self) -> int:
        """Updates the replay ratio allows now, minus those made."""
        return self.ratio.updates_due(self.ledger.counters.trainable_steps,
                                      self.trainer.updates)

    def _maybe_train(self) -> bool:
        due = self.updates_due()
        if due <= 0 or len(self.replay) < self.cfg.learning_starts:
            return False
        if due > BEHIND_WARNING:
            self._log.warning("behind", "training is %d updates behind the replay ratio "
                              "(1 per %d env steps)", due, self.cfg.update_every)
        out = self.trainer.update(self.replay.sample(self.cfg.batch_size))
        self.stats_out.on_update(out, self.epsilon(), self.ledger.counters.env_steps)
        if self.trainer.updates % self.cfg.publish_every == 0:
            self._publish_weights()
        return True

    def epsilon(self) -> float:
        return cluster_epsilon(self.cfg, self.ledger.counters.env_steps)

    def env_steps_allowed(self) -> int:
        c = self.ledger.counters
        return self.ratio.env_steps_allowed(c.env_steps, c.trainable_steps,
                                            self.trainer.updates, len(self.replay))

    def _maybe_release_actors(self) -> None:
        """Idle with pacing: tell the actors when they may go further than the last weights
        said (learning has not started, or training caught up)."""
        if self.cfg.pace_actors and self.weights.should_release(self.env_steps_allowed()):
            self._publish_weights()

    def _publish_weights(self) -> None:
        self.weights.publish(self.trainer.weights(), env_steps=self.ledger.counters.env_steps,
                             epsilon=self.epsilon(), env_steps_allowed=self.env_steps_allowed())

    # --- checkpoints and stats -----------------------------------------------------------

    def save_checkpoint(self, flights: int) -> Path:
        """Write `flights-NNNNNN.pt` and announce it on `ns/checkpoints`."""
        saved = state.save(self.run_dir, flights, self.trainer, self.ledger,
                           self.weights.version, self.cfg)
        log.info("checkpoint %s (%d env steps, weights v%d)", saved.path, saved.env_steps,
                 saved.weights_version)
        try:
            routes.CHECKPOINTS.publish(self.transport, self.ns, wire.CheckpointAnnouncement(
                path=str(saved.path.resolve()), flights=flights, env_steps=saved.env_steps,
                weights_version=saved.weights_version))
        except Exception as e:  # the transport may already be closed at shutdown
            log.debug("checkpoint announcement not sent: %s", e)
        return saved.path

    def _restore(self) -> int:
        restored = state.restore(self.run_dir, self.trainer, self.ledger)
        if restored is None:
            log.warning("--resume: no checkpoint in %s, starting a new run", self.run_dir)
            return 0
        path, version = restored
        c = self.ledger.counters
        log.info("resumed from %s: %d flights, %d env steps, %d updates, weights v%d", path,
                 c.flights, c.env_steps, self.trainer.updates, version)
        return version

    def stats(self) -> dict[str, Any]:
        """What `learner_stats.json` holds (docs/design.md §3.5)."""
        books, updates = self.ledger.snapshot(), self.trainer.updates
        return self.stats_out.compose(
            books, updates=updates, weights_version=self.weights.version,
            target_syncs=self.trainer.target_syncs, replay_size=len(self.replay),
            updates_behind=max(0, self.ratio.updates_due(books["trainable_steps"], updates)),
            epsilon=self.epsilon(), loss=self.trainer.loss, q_mean=self.trainer.q_mean,
            finished=self.finished)

    def write_stats(self) -> None:
        self.stats_out.write(self.stats())
