"""`evaluator --follow` as a process over Zenoh: it evaluates what the learner announces and
stops with its workers."""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import pytest
from support.evaluations import announce, evaluated
from support.procs import niceness_in_group
from support.waits import read_json, unique_namespace, wait_for

from common.protocol import routes, wire
from common.runtime import free_port
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config
from evaluator import report


def _start(processes, run, ns: str, port: int, *extra: str):
    return processes.start("evaluator", "evaluator", "--follow", "--run-dir", str(run),
                           "--listen", f"tcp/127.0.0.1:{port}", "--namespace", ns,
                           "--no-progress", *extra)


@pytest.mark.slow
def test_follow_process_over_zenoh(processes, smoke_run_dir, tmp_path):
    run, ns, port = tmp_path / "run", unique_namespace(), free_port()
    (run / "checkpoints").mkdir(parents=True)
    proc = _start(processes, run, ns, port, "--flights", "6", "--workers", "1",
                  "--poll-interval", "60")  # found by its announcement, not a poll
    alive: list[str] = []
    with ZenohTransport.open(make_zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])) as transport:
        reports: list[wire.EvalReport] = []
        transport.subscribe(routes.EVAL_REPORTS.key(ns),
                            lambda _k, b: reports.append(wire.decode_eval_report(b)))
        transport.watch_tokens(routes.ALIVE_EVALUATOR.key(ns), alive.append, alive.remove)
        wait_for(lambda: alive, 60, "the evaluator's liveliness token")
        path = Path(shutil.copy(smoke_run_dir / "checkpoints" / "flights-000003.pt",
                                run / "checkpoints" / "flights-000003.pt"))
        announce(transport, ns, path.resolve(), 3)
        wait_for(lambda: str(path.resolve()) in evaluated(run / "eval"), 60,
                 "the new checkpoint in report.json")
        wait_for(lambda: reports, 10, "the evaluation report on the network")
        assert reports[0].flights_trained == 3
        assert processes.stop(proc, signal.SIGTERM) == 0
        wait_for(lambda: not alive, 10, "the evaluator's token to leave")
    data = read_json(run / "eval" / report.REPORT_JSON)
    assert data["checkpoint"] == str(path.resolve()) and data["flights"] == 6
    assert "flights-000003.pt" in processes.output(proc)  # the final table


@pytest.mark.slow
def test_follow_process_stops_mid_evaluation_with_its_workers(processes, smoke_run_dir,
                                                              tmp_path):
    run, ns, port = tmp_path / "run", unique_namespace(), free_port()
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(smoke_run_dir / "checkpoints" / "flights-000003.pt", run / "checkpoints")
    proc = _start(processes, run, ns, port, "--flights", "1000000", "--workers", "2",
                  "--nice", "7")
    wait_for(lambda: "flights-000003.pt" in processes.output(proc, "err"), 60,
             "the evaluation to start")
    wait_for(lambda: len(niceness_in_group(proc.pid)) >= 3, 30, "the two workers")
    assert set(niceness_in_group(proc.pid).values()) == {7}  # the workers inherit it
    assert processes.stop(proc, signal.SIGINT, timeout=20) == 0
    assert not (run / "eval" / report.REPORT_JSON).exists()

    def group_gone() -> bool:  # the workers share the evaluator's process group
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return True
        return False

    wait_for(group_gone, 10, "the worker processes to exit")
