"""`evaluator --follow` in this process: checkpoints evaluated as announced or found, resume,
clean stop."""

from __future__ import annotations

import shutil
import threading
import time
from dataclasses import replace
from pathlib import Path

from support.evaluations import announce, evaluated
from support.waits import read_json, wait_for

from common.protocol import routes, wire
from common.protocol.checkpoint import load_checkpoint, save_checkpoint
from common.transport.memory import InMemoryBus, InMemoryTransport
from evaluator import report, trace
from evaluator.evaluate import EvalOptions, evaluate
from evaluator.follow import Follower
from evaluator.metrics import METRIC_KEYS
from evaluator.policy import from_checkpoint

OPTIONS = EvalOptions(flights=4, workers=1, progress=False)


class _Running:
    """A `Follower` in a thread over the in-memory bus, with a listener for its reports."""

    def __init__(self, run_dir, poll_interval: float, options: EvalOptions = OPTIONS) -> None:
        self.bus, self.ns, self.stop = InMemoryBus(), "f", threading.Event()
        self.peer = InMemoryTransport(self.bus)
        self.reports: list[wire.EvalReport] = []
        self.alive: list[str] = []
        self.peer.subscribe(routes.EVAL_REPORTS.key(self.ns),
                            lambda _k, b: self.reports.append(wire.decode_eval_report(b)))
        self.peer.watch_tokens(routes.ALIVE_EVALUATOR.key(self.ns), self.alive.append,
                               self.alive.remove)
        self.follower = Follower(run_dir, run_dir / "eval", options,
                                 InMemoryTransport(self.bus), namespace=self.ns,
                                 poll_interval=poll_interval)
        self.follower.start()
        self.thread = threading.Thread(target=self.follower.run, args=(self.stop,), daemon=True)
        self.thread.start()
        wait_for(lambda: self.alive, 10, "the evaluator's liveliness token")

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=30)
        assert not self.thread.is_alive(), "the follower did not stop"
        self.follower.close()
        assert not self.alive, "the liveliness token outlived the follower"
        self.peer.close()


def test_follow_evaluates_announced_checkpoints(smoke_run_dir, tmp_path):
    run, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    (run / "checkpoints").mkdir(parents=True)
    elsewhere.mkdir()
    src = smoke_run_dir / "checkpoints" / "flights-000003.pt"
    running = _Running(run, poll_interval=60)  # only an announcement can be seen in time
    try:
        running.peer.publish(routes.CHECKPOINTS.key(running.ns), b"\x93garbage")  # dropped, counted
        outside = Path(shutil.copy(src, elsewhere / "flights-000009.pt"))  # a dir poll never sees
        announce(running.peer, running.ns, outside, 9)
        wait_for(lambda: str(outside.resolve()) in evaluated(run / "eval"), 30,
                 "the announced checkpoint in the report")
        wait_for(lambda: running.reports, 5, "a published evaluation report")
        msg = running.reports[0]
        assert msg.checkpoint == str(outside.resolve()) and msg.flights_trained == 3
        assert set(METRIC_KEYS) <= set(msg.metrics) and msg.metrics["flights"] == 4
        assert running.follower.stats.announcements_rejected == 1
        assert running.follower.stats.announcements == 1
    finally:
        running.close()


def test_follow_resumes_polls_and_reevaluates_rewritten_checkpoints(smoke_run_dir, tmp_path):
    run = tmp_path / "run"
    ckpts = run / "checkpoints"
    ckpts.mkdir(parents=True)
    first = shutil.copy(smoke_run_dir / "checkpoints" / "flights-000003.pt", ckpts)
    evaluate(from_checkpoint(first), OPTIONS, run / "eval")  # a previous evaluator's work
    before = read_json(run / "eval" / report.REPORT_JSON)["evaluations"][0]
    running = _Running(run, poll_interval=0.2)
    try:
        second = Path(shutil.copy(smoke_run_dir / "checkpoints" / "flights-000006.pt", ckpts))
        wait_for(lambda: str(second.resolve()) in evaluated(run / "eval"), 30,
                 "the polled checkpoint in the report")
        assert running.follower.stats.evaluated == 1  # flights-000003 was not flown again
        evaluations = read_json(run / "eval" / report.REPORT_JSON)["evaluations"]
        assert evaluations[0] == before and [e["flights_trained"] for e in evaluations] == [3, 6]
        # the learner's final checkpoint may reuse a name: new weights, so evaluated again
        state = load_checkpoint(second)
        state["weights_version"] += 100
        save_checkpoint(second, state)
        wait_for(lambda: any(e["weights_version"] == state["weights_version"]
                             for e in read_json(run / "eval" / report.REPORT_JSON)
                             ["evaluations"]), 30, "the rewritten checkpoint re-evaluated")
        (ckpts / "flights-000009.pt").write_bytes(b"not a checkpoint")  # logged, skipped
        wait_for(lambda: running.follower.stats.checkpoints_rejected == 1, 10,
                 "the corrupt checkpoint rejected")
        assert running.thread.is_alive()
        assert running.follower.stats.evaluated == 2 and len(running.reports) == 2
    finally:
        running.close()


def test_follow_with_trace_writes_each_checkpoints_flights_beside_the_report(smoke_run_dir,
                                                                           tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    running = _Running(run, poll_interval=0.2, options=replace(OPTIONS, trace=True))
    try:
        shutil.copy(smoke_run_dir / "checkpoints" / "flights-000003.pt", run / "checkpoints")
        wait_for(lambda: running.follower.stats.evaluated == 1, 30, "the polled checkpoint flown")
        flights = trace.load(run / "eval" / "traces" / "flights-000003.jsonl")
        assert [f["index"] for f in flights] == list(range(OPTIONS.flights))
        assert all(len(f["action"]) == f["steps"] > 0 for f in flights)
    finally:
        running.close()


def test_follow_abandons_a_half_done_evaluation_on_stop(smoke_run_dir, tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(smoke_run_dir / "checkpoints" / "flights-000003.pt", run / "checkpoints")
    running = _Running(run, poll_interval=60, options=EvalOptions(flights=10**6, workers=1,
                                                                  progress=False))
    time.sleep(0.5)  # flying
    started = time.monotonic()
    running.close()
    assert time.monotonic() - started < 10
    assert not (run / "eval" / report.REPORT_JSON).exists()
