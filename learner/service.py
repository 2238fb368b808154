"""The learner (docs/design.md §3.5): its threads, and how its parts are wired together.

Three threads. Transport threads decode and check each message (`common.protocol.routes`)
and put it on a bounded inbox; when the inbox is full they block, which is backpressure all
the way to the actors' BLOCK publishers. The ingest thread accounts for every transition
(`learner.ledger`) and feeds the replay (`learner.replay`). The training thread (`run`)
trains at the replay ratio and never faster (`common.schedule.ReplayRatio`), copies the
target network (`learner.trainer`) and publishes weights (`learner.publisher`).

Checkpoints (`learner.state`) are written every `checkpoint_every` training flights by the
ingest thread, at the flight that completes them (so none is skipped however fast flights
end), and once more by `close`; policy snapshots (the flying networks alone) every
`policy_every` flights between them, by the same thread. A finished run's last checkpoint
is the one of its `flights`, written by `close` only: the state training ended with, named
by the flights the run trained for even when another actor's flight ended before the learner
stopped (the ledger still counts that flight's transitions, which no update used). Stats and
curves are `learner.stats`.

The learner tracks which actors are alive (their liveliness tokens): every weights version
carries their ids, which give each actor its rank and the cluster's size, and a join or a
leave makes a new version. When the preset's flights are trained, `close` writes the last
checkpoint and announces `ns/finished`; it then waits (up to `FINISH_GRACE_S`) for the actors
to leave, so the announcement reaches them before the session closes. One learner per run
directory: a second one is refused (`common.runtime.DirectoryLock`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import torch

from common.config import TrainConfig
from common.contracts import Closeable, Transport
from common.protocol import checkpoint as ckpt
from common.protocol import routes, wire
from common.runtime import DirectoryLock, RateLimitedLog
from common.schedule import ReplayRatio, cluster_epsilon, learning_rate, resets_due
from learner import state
from learner.ledger import Ledger
from learner.metrics import Metric, learner_metrics
from learner.publisher import WeightsPublisher
from learner.replay import Batch, ReplayBuffer, StaleEpisodeError
from learner.stats import STATS_PERIOD_S, LearnerStats
from learner.trainer import Trainer, resolve_precision

log = logging.getLogger("quadnav.learner")

INBOX_SIZE = 512
"""Messages waiting for the ingest thread (~100 KB each) before transport threads block."""
INGEST_STOP_S = 60.0
"""How long `close` waits for the ingest thread to finish the message in hand (a checkpoint
at worst) and what is still queued (without saving: the final checkpoint covers it)."""
BEHIND_WARNING = 20
"""Updates the training thread may lag behind the replay ratio, beyond its usual lag
(`ReplayRatio.usual_lag`), before it says so."""
FINISH_GRACE_S = 10.0
"""After announcing the end, how long the learner waits for its actors to leave."""
FINISH_MIN_S = 0.5
"""... and at least this long, so the announcement leaves before the session closes."""


class Learner:
    """A `common.contracts.Role`: `start()`, then `run(stop)`, then `close()`."""

    def __init__(self, cfg: TrainConfig, transport: Transport, run_dir: str | Path, *,
                 namespace: str = routes.DEFAULT_NAMESPACE, resume: bool = False,
                 seed: int = 0, keep_replay: bool = True, device: str = "cpu",
                 precision: str = "fp32", pipeline: bool = False) -> None:
        self.cfg, self.transport = cfg, transport
        self.keep_replay = keep_replay
        """Save the replay with every checkpoint, and restore it on `resume`."""
        self.ns = routes.check_namespace(namespace)
        self.run_dir = Path(run_dir)
        self._dir_lock = DirectoryLock(self.run_dir, "a learner")  # DirectoryInUse if held
        try:
            version = self._build(cfg, seed, torch.device(device), precision, pipeline, resume)
        except BaseException:
            self._dir_lock.close()
            raise
        self.weights = WeightsPublisher(transport, self.ns, version)
        self.finished = self.finished_before = self.ledger.counters.flights >= cfg.flights
        """`finished_before`: resumed on a run that had trained all its flights already."""
        self._roster_changed = threading.Event()
        self.health_timeout = 60.0
        """`health` fails after this many seconds without an update that was due."""
        self._updated_at = self._received_at = time.monotonic()
        self._pretraining_until = 0  # the updates count that ends `demo_updates`, once begun
        self._pretraining_from = 0  # and the one it began at
        self._pretraining_since = 0.0
        self._log = RateLimitedLog(log)
        self._inbox: queue.Queue[wire.TransitionBatch | wire.EpisodeSummary | Future[Path]
                                 | None] = queue.Queue(INBOX_SIZE)
        self._work = threading.Event()  # set by ingest when there may be something to do
        self._closing = threading.Event()  # ingest: no more milestone checkpoints
        self._ingest_thread = threading.Thread(target=self._ingest_loop, name="ingest",
                                               daemon=True)
        self._handles: list[Closeable] = []
        self._presence: list[Closeable] = []

    def _build(self, cfg: TrainConfig, seed: int, device: torch.device, precision: str,
               pipeline: bool, resume: bool) -> int:
        """The parts (under the run directory's lock); returns the weights version to go on
        from. `ValueError` for a precision the device lacks, `CheckpointError` on resume."""
        self.ratio = ReplayRatio.of(cfg)
        precision = resolve_precision(precision, device, cfg)  # "auto" probes: after the lock
        self.trainer = Trainer(cfg, seed, device=device, precision=precision, pipeline=pipeline)
        log.info("training on %s in %s with %d threads%s", device, precision,
                 torch.get_num_threads(), " and a helper thread" if pipeline else "")
        self.replay = ReplayBuffer(cfg.replay_capacity, n_step=cfg.n_step, gamma=cfg.gamma,
                                   seed=seed, priority_exponent=cfg.per_alpha)
        self.ledger = Ledger(cfg.checkpoint_every)
        self.stats_out = LearnerStats(self.run_dir)
        return self._restore() if resume else 0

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
        ]
        self._presence += [routes.ALIVE_ACTOR.watch(t, ns, self._on_join, self._on_leave),
                           routes.ALIVE_LEARNER.declare(t, ns)]
        c = self.ledger.counters
        if self.finished_before:
            log.info("the run in %s is finished already (%d of %d flights trained); nothing "
                     "to do", self.run_dir, c.flights, self.cfg.flights)
            return
        log.info("learner up: namespace %r, run dir %s, %d env steps, %d flights so far",
                 ns, self.run_dir, c.env_steps, c.flights)

    def run(self, stop: threading.Event) -> None:
        """Train until `stop` is set or the preset's flights are done."""
        next_stats = 0.0
        while not stop.is_set() and not self.finished_before:
            if self._roster_changed.is_set():  # new ranks for everyone
                self._roster_changed.clear()
                self._publish_weights()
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
        """Final checkpoint (SIGINT/SIGTERM or done), stats, and release the transport.

        Done, the learner writes its last checkpoint first, then announces the end naming it,
        and goes on receiving (and counting) what the actors send until they have left."""
        last = None
        if self.finished:
            last = self._last_checkpoint()
            self._announce_finished(last)
        for h in reversed(self._handles):
            h.close()
        self._handles.clear()
        self.weights.close()
        self.trainer.close()
        if self._ingest_thread.is_alive():
            # What is still queued is ingested but not checkpointed flight by flight: a
            # backlog of saves could outlast any wait, and a save must never race the last.
            self._closing.set()
            self._inbox.put(None)
            self._ingest_thread.join(timeout=INGEST_STOP_S)
        if self._ingest_thread.is_alive():
            log.error("the ingest thread is still busy after %.0f s: no final checkpoint "
                      "(--resume goes on from the last one written)", INGEST_STOP_S)
        elif last is None:
            self.save_checkpoint(self.ledger.counters.flights)
        self.write_stats()
        self.stats_out.close()
        for h in reversed(self._presence):
            h.close()
        self._presence.clear()
        self._dir_lock.close()

    def _last_checkpoint(self) -> Path:
        """The run's last checkpoint, of its `flights`: written now, by the ingest thread
        (which owns the replay and the ledger) while it runs; a finished run's, when
        resumed."""
        if self.finished_before:
            return ckpt.list_checkpoints(self.run_dir)[-1]
        if not self._ingest_thread.is_alive():
            return self.save_checkpoint(self.cfg.flights)
        saved: Future[Path] = Future()
        self._inbox.put(saved)
        return saved.result()

    def _announce_finished(self, last: Path) -> None:
        c, flights = self.ledger.counters, self.cfg.flights
        try:
            routes.FINISHED.publish(self.transport, self.ns, wire.RunFinished(
                flights=flights, env_steps=c.env_steps, checkpoint=str(last.resolve())))
        except Exception as e:  # the transport may be broken: the actors then time out
            log.warning("could not announce the end of the run: %s", e)
            return
        began = time.monotonic()
        while time.monotonic() - began < FINISH_MIN_S or (
                self.ledger.alive_ids() and time.monotonic() - began < FINISH_GRACE_S):
            time.sleep(0.05)
        left = self.ledger.alive_ids()
        log.info("run finished: the %d flights asked for are trained (%d ended by now: "
                 "flights are counted until the actors leave), announced on %s%s",
                 flights, c.flights, routes.FINISHED.key(self.ns),
                 f"; actors {list(left)} still alive" if left else "; every actor has left")

    # --- ingest (the ingest thread) ------------------------------------------------------

    def _ingest_loop(self) -> None:
        while (msg := self._inbox.get()) is not None:
            if isinstance(msg, wire.TransitionBatch):
                self._ingest_batch(msg)
            elif isinstance(msg, Future):  # `_last_checkpoint`
                try:
                    msg.set_result(self.save_checkpoint(self.cfg.flights))
                except BaseException as e:
                    msg.set_exception(e)
            else:
                self.ledger.report(msg)
                self.stats_out.on_episode(msg, self.ledger.counters.env_steps)
            self._work.set()

    def _ingest_batch(self, batch: wire.TransitionBatch) -> None:
        actor, n = batch.actor, len(batch)
        self._received_at = time.monotonic()
        verdict = self.ledger.accept(batch)
        if verdict.restarted:
            log.info("actor %d restarted its sequence at %d", actor, batch.seq)
        if verdict.lost:
            self._log.warning(f"gap {actor}", "actor %d: %d transitions lost (got seq %d)",
                              actor, verdict.lost, batch.seq)
        if (verdict.flight is not None and verdict.flight < self.cfg.flights
                and not self._closing.is_set()):
            if verdict.milestone is not None:
                self.save_checkpoint(verdict.milestone)  # every checkpoint_every flights
            elif self.cfg.policy_every and verdict.flight % self.cfg.policy_every == 0:
                self.save_policy(verdict.flight)
        if not verdict.usable:
            self.replay.discard_episode(actor)
            self.ledger.drop(actor, n)
            return
        if batch.first_frame is not None:
            self.replay.start_episode(actor, batch.first_frame, batch.first_state)
        for i in range(n):
            try:
                self.replay.add(actor, int(batch.actions[i]), float(batch.rewards[i]),
                                batch.frames[i], bool(batch.terminated[i]),
                                bool(batch.truncated[i]), batch.states[i],
                                int(batch.experts[i]))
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
        self._roster_changed.set()
        self._work.set()

    def _on_leave(self, actor: int) -> None:
        log.info("actor %d left (%d alive)", actor, self.ledger.leave(actor))
        self._roster_changed.set()
        self._work.set()

    # --- training (the training thread) --------------------------------------------------

    def updates_due(self) -> int:
        """Updates the replay ratio allows now, minus those made."""
        c = self.ledger.counters
        return self.ratio.updates_due(c.trainable_steps, self.trainer.updates, c.env_steps)

    def _maybe_train(self) -> bool:
        due = self.updates_due()
        if due <= 0 or len(self.replay) < self.cfg.learning_starts:
            return False
        pretraining = self._pretraining(due)  # due by design, not a learner falling behind
        lag = self.ratio.usual_lag(len(self.ledger.alive), self.cfg.transition_batch)
        if not pretraining and due > BEHIND_WARNING + lag:
            self._log.warning("behind", "training is %d updates behind the replay ratio "
                              "(1 per %d env steps)", due, self.cfg.update_every)
        flights = self.ledger.counters.flights
        if self.cfg.lr_end > 0:
            self.trainer.set_lr(learning_rate(self.cfg, flights))
        if self.trainer.resets < resets_due(self.cfg, flights):
            self.trainer.reset()
            log.info("reset %d of the networks at %d training flights (%d updates)",
                     self.trainer.resets, flights, self.trainer.updates)
        batch, out = self.trainer.step(self._sample)
        if pretraining and self.cfg.demo_target_every:
            made = self.trainer.updates - self._pretraining_from
            if made % self.cfg.demo_target_every == 0:
                self.trainer.copy_target()
                log.info("target copied after %d pre-training updates", made)
        if pretraining and self.trainer.updates == self._pretraining_until:
            log.info("pre-training done in %.0f s: the actors fly on",
                     time.monotonic() - self._pretraining_since)
        if "td_errors" in out:  # prioritized replay: the batch's new priorities
            self.replay.update_priorities(batch.indices, out["td_errors"], batch.stamps)
        self._updated_at = time.monotonic()
        self.stats_out.on_update(out, self.epsilon(), self.ledger.counters.env_steps)
        if self.trainer.updates % self.cfg.publish_every == 0:
            self._publish_weights()
        return True

    def _pretraining(self, due: int) -> bool:
        """Whether the next update is one of `demo_updates`' (logged as they begin)."""
        owed = self.ratio.pretraining(self.ledger.counters.env_steps)
        if not self._pretraining_until and 0 < owed <= due:  # (a resumed run has made them)
            self._pretraining_from = self.trainer.updates
            self._pretraining_until = self.trainer.updates + due
            self._pretraining_since = time.monotonic()
            log.info("pre-training: %d updates on the demonstrations while the actors wait "
                     "(demo_updates)", due)
        return self.trainer.updates < self._pretraining_until

    def _sample(self) -> Batch:
        return self.replay.sample(self.cfg.batch_size, beta=self.cfg.per_beta)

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
                             epsilon=self.epsilon(), env_steps_allowed=self.env_steps_allowed(),
                             actors=self.ledger.alive_ids())

    # --- checkpoints and stats -----------------------------------------------------------

    def save_checkpoint(self, flights: int) -> Path:
        """Write `flights-NNNNNN.pt` and announce it on `ns/checkpoints`."""
        saved = state.save(self.run_dir, flights, self.trainer, self.ledger,
                           self.weights.version, self.cfg,
                           self.replay if self.keep_replay else None)
        with_replay = "" if saved.replay_size is None else (
            f", replay of {saved.replay_size} transitions")
        log.info("checkpoint %s (%d env steps, weights v%d%s; %.2f s)", saved.path,
                 saved.env_steps, saved.weights_version, with_replay, saved.seconds)
        try:
            routes.CHECKPOINTS.publish(self.transport, self.ns, wire.CheckpointAnnouncement(
                path=str(saved.path.resolve()), flights=flights, env_steps=saved.env_steps,
                weights_version=saved.weights_version))
        except Exception as e:  # the transport may already be closed at shutdown
            log.debug("checkpoint announcement not sent: %s", e)
        return saved.path

    def save_policy(self, flights: int) -> Path:
        """Write the policy snapshot `policies/flights-NNNNNN.pt` (`policy_every`)."""
        saved = state.save_policy(self.run_dir, flights, self.trainer,
                                  self.ledger.counters.env_steps, self.weights.version,
                                  self.cfg)
        log.info("policy snapshot %s (%d env steps, weights v%d; %.3f s)", saved.path,
                 saved.env_steps, saved.weights_version, saved.seconds)
        return saved.path

    def _restore(self) -> int:
        restored = state.restore(self.run_dir, self.trainer, self.ledger,
                                 self.replay if self.keep_replay else None)
        if restored is None:
            log.warning("--resume: no checkpoint in %s, starting a new run", self.run_dir)
            return 0
        path, version = restored
        c = self.ledger.counters
        log.info("resumed from %s: %d flights, %d env steps, %d updates, weights v%d", path,
                 c.flights, c.env_steps, self.trainer.updates, version)
        return version

    def figures(self) -> dict[str, Any]:
        """The counts and figures of now: the ledger's, the trainer's and the learner's own
        (what the stats and the metrics are made of)."""
        books, updates = self.ledger.snapshot(), self.trainer.updates
        return {**books, "updates": updates, "weights_version": self.weights.version,
                "target_syncs": self.trainer.target_syncs, "resets": self.trainer.resets,
                "replay_size": len(self.replay),
                "updates_behind": max(0, self.ratio.updates_due(
                    books["trainable_steps"], updates, books["env_steps"])),
                "pretraining_left": max(0, self._pretraining_until - updates),
                "epsilon": self.epsilon(), "loss": self.trainer.loss,
                "q_mean": self.trainer.q_mean, "finished": self.finished}

    def stats(self) -> dict[str, Any]:
        """What `learner_stats.json` holds (docs/design.md §3.5)."""
        return self.stats_out.compose(self.figures())

    def metrics(self) -> list[Metric]:
        """`--metrics-port`'s figures (`common.metrics`), from the same counts as the stats."""
        return learner_metrics({**self.figures(), **self.stats_out.recent()}, self.weights.lag,
                               self.cfg.update_every)

    def health(self) -> str | None:
        """Unhealthy when actors have sent in the last `health_timeout` s, updates are due,
        and none was made for that long."""
        now, limit = time.monotonic(), self.health_timeout
        if (now - self._received_at < limit and now - self._updated_at > limit
                and self.updates_due() > 0 and len(self.replay) >= self.cfg.learning_starts):
            return (f"no update for {now - self._updated_at:.0f} s while actors send "
                    f"({self.updates_due()} due)")
        return None

    def write_stats(self) -> None:
        self.stats_out.write(self.stats())
