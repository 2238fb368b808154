"""`evaluator --follow`: test each checkpoint of a running learner as it appears.

The learner writes `RUN_DIR/checkpoints/flights-NNNNNN.pt` every 100 training flights
(paper §IV-A) and announces it on `ns/checkpoints`. The follower:

- first evaluates every checkpoint already on disk that `RUN_DIR/eval/report.json` lacks (so a
  restarted evaluator resumes where it stopped), in training order;
- then evaluates each new checkpoint when announced, and also finds new ones by listing the
  directory every `poll_interval` s, because an announcement can be missed (the evaluator was
  down, or the network was);
- re-evaluates a checkpoint whose file changed and whose weights version differs from the one
  in the report (the learner's final checkpoint can reuse a milestone's name);
- after each evaluation rewrites report.json/md and the figures, and publishes a
  `wire.EvalReport` on `ns/eval_reports`;
- holds the liveliness token `ns/alive/evaluator` while it runs;
- when the learner announces the end of the run (`ns/finished`), evaluates what it has not
  yet (the last checkpoint included) and returns;
- stops as soon as `stop` is set (SIGINT/SIGTERM), abandoning a half-done evaluation.

An announcement's path is the learner's; when that path does not exist here (another machine,
another mount point) the file of the same name in this `RUN_DIR/checkpoints/` is used.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from common.contracts import Closeable, Transport
from common.metrics import Metric, counter, gauge
from common.protocol import routes, wire
from common.protocol.checkpoint import CheckpointError, checkpoint_dir, list_checkpoints
from common.runtime import RateLimitedLog
from evaluator import report
from evaluator.evaluate import EvalOptions, evaluate
from evaluator.metrics import METRIC_KEYS, Evaluation
from evaluator.policy import from_checkpoint
from evaluator.protocol import EvaluationInterrupted

log = logging.getLogger("quadnav.evaluator")

#: The metrics an `EvalReport` carries, as floats.
REPORT_METRICS = (*METRIC_KEYS, "flights")
_FLIGHTS_IN_NAME = re.compile(r"^flights-(\d+)\.pt$")
FRESH_S = 2.0
"""A file modified this recently that does not load may still be being copied in by hand (the
learner's own writes are atomic): it is retried shortly instead of rejected."""


@dataclass
class FollowStats:
    evaluated: int = 0
    announcements: int = 0
    announcements_rejected: int = 0
    checkpoints_rejected: int = 0
    finished: bool = False
    """The learner announced the end of the run, and everything it wrote was evaluated."""


class Follower:
    """A `common.contracts.Role` that evaluates a run directory's checkpoints as they come."""

    def __init__(self, run_dir: str | Path, out_dir: str | Path, options: EvalOptions,
                 transport: Transport, *, namespace: str = routes.DEFAULT_NAMESPACE,
                 poll_interval: float = 5.0) -> None:
        self.run_dir, self.out_dir = Path(run_dir), Path(out_dir)
        self.options, self.transport = options, transport
        self.ns = routes.check_namespace(namespace)
        self.poll_interval = poll_interval
        self.stats = FollowStats()
        self._lock = threading.Lock()
        self._announced: set[Path] = set()
        self._wake = threading.Event()
        self._run_over: wire.RunFinished | None = None
        self._last: Evaluation | None = None
        self._seen: dict[Path, tuple[int, int, int]] = {}  # file signature when last looked at
        self._retry_soon = False
        self._log = RateLimitedLog(log)
        self._handles: list[Closeable] = []

    def start(self) -> None:
        t, ns = self.transport, self.ns
        self._handles += [
            routes.CHECKPOINTS.subscribe(t, ns, self._on_announcement, self._on_rejected),
            routes.FINISHED.subscribe(t, ns, self._on_finished, self._on_rejected),
            routes.ALIVE_EVALUATOR.declare(t, ns),
        ]
        log.info("following %s (announcements on %s, polling every %g s)", self.run_dir,
                 routes.CHECKPOINTS.key(ns), self.poll_interval)

    def run(self, stop: threading.Event) -> None:
        """Evaluate checkpoints until `stop` is set, or until the run is over and each of its
        checkpoints is evaluated."""
        while not stop.is_set():
            over = self._run_over  # read before catching up: what it announced is on disk
            self._catch_up(stop)
            if over is not None and not stop.is_set():
                self.stats.finished = True
                log.info("the learner finished the run (%d flights) and every checkpoint is "
                         "evaluated: done", over.flights)
                return
            self._wait(stop)
        log.info("stopped: %s", self.stats)

    def metrics(self) -> list[Metric]:
        """`--metrics-port`'s figures (`common.metrics`)."""
        s, last = self.stats, self._last
        out = [counter("checkpoints_evaluated", "Checkpoints evaluated.", s.evaluated),
               counter("checkpoints_rejected", "Checkpoint files that could not be used.",
                       s.checkpoints_rejected),
               counter("announcements", "Checkpoint announcements received.",
                       s.announcements),
               counter("announcements_rejected", "Malformed announcements dropped.",
                       s.announcements_rejected)]
        if last is not None:
            out += [gauge("eval_flights_trained", "Training flights of the checkpoint last "
                          "evaluated.", last.flights_trained),
                    gauge("eval_collision_rate", "Its collision rate on the test flights.",
                          last.collision_rate),
                    gauge("eval_success_rate", "Its success rate on the test flights.",
                          last.success_rate)]
        return out

    def health(self) -> str | None:
        """Always healthy while it runs (an evaluation can take long)."""
        return None

    def close(self) -> None:
        for handle in reversed(self._handles):
            handle.close()
        self._handles.clear()

    # --- finding checkpoints --------------------------------------------------------------

    def _on_rejected(self, rejected: routes.Rejected) -> None:
        with self._lock:
            self.stats.announcements_rejected += 1
            n = self.stats.announcements_rejected
        self._log.warning("announcement", "malformed checkpoint announcement dropped (%d so "
                          "far): %s", n, rejected.error)

    def _on_announcement(self, msg: wire.CheckpointAnnouncement) -> None:
        with self._lock:
            self.stats.announcements += 1
        self._take(msg.path)

    def _take(self, announced: str) -> None:
        """Evaluate the checkpoint at the learner's path `announced` next (or this run
        directory's file of that name)."""
        path = Path(announced)
        if not path.is_file():
            path = checkpoint_dir(self.run_dir) / path.name
        with self._lock:
            self._announced.add(path.resolve())
        self._wake.set()

    def _on_finished(self, msg: wire.RunFinished) -> None:
        self._take(msg.checkpoint)  # the last checkpoint, should its announcement be lost
        self._run_over = msg
        self._wake.set()

    def _candidates(self) -> list[Path]:
        """Announced and on-disk checkpoints, in training order (flights in the name)."""
        with self._lock:
            announced, self._announced = self._announced, set()
        found = {p.resolve() for p in list_checkpoints(self.run_dir)} | announced

        def order(p: Path) -> tuple[int, str]:
            m = _FLIGHTS_IN_NAME.match(p.name)
            return (int(m.group(1)) if m else 1 << 62, str(p))

        return sorted(found, key=order)

    def _wait(self, stop: threading.Event) -> None:
        period = min(self.poll_interval, 0.5) if self._retry_soon else self.poll_interval
        self._retry_soon = False
        deadline = time.monotonic() + period
        while not stop.is_set() and not self._wake.is_set() and time.monotonic() < deadline:
            self._wake.wait(0.25)
        self._wake.clear()

    # --- evaluating them ------------------------------------------------------------------

    def _catch_up(self, stop: threading.Event) -> None:
        for path in self._candidates():
            if stop.is_set():
                return
            try:
                st = path.stat()
            except OSError:
                log.warning("announced checkpoint %s not found here; ignored", path)
                continue
            signature = (st.st_ino, st.st_size, st.st_mtime_ns)
            if self._seen.get(path) == signature:
                continue
            self._seen[path] = signature  # a bad file is retried only once it changes
            try:
                policy = from_checkpoint(path)
            except CheckpointError as e:
                if time.time() - st.st_mtime < FRESH_S:  # still being copied in? look again
                    del self._seen[path]
                    self._retry_soon = True
                    log.debug("%s (retrying: the file is fresh)", e)
                    continue
                self.stats.checkpoints_rejected += 1
                log.error("%s", e)
                continue
            settings = self.options.settings_for(policy)
            wanted = settings.protocol(self.options.flights)
            if any(e.checkpoint == policy.name and e.weights_version == policy.weights_version
                   and e.protocol() == wanted for e in report.load_evaluations(self.out_dir)):
                continue  # already in the report (a restarted evaluator resumes)
            try:
                evaluation, _ = evaluate(policy, self.options, self.out_dir, stop)
            except EvaluationInterrupted:
                log.info("%s: evaluation abandoned", path.name)
                del self._seen[path]
                return
            self.stats.evaluated += 1
            self._last = evaluation
            self._publish(evaluation)

    def _publish(self, evaluation: Evaluation) -> None:
        msg = wire.EvalReport(checkpoint=evaluation.checkpoint,
                              flights_trained=evaluation.flights_trained,
                              metrics={k: float(getattr(evaluation, k)) for k in REPORT_METRICS})
        try:
            routes.EVAL_REPORTS.publish(self.transport, self.ns, msg)
        except Exception as e:  # the report is on disk whatever the network does
            log.warning("evaluation report not published: %s", e)
