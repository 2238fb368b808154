"""`quadnav up`: the one-command local cluster."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from support.procs import command_line, niceness, processes_mentioning
from support.waits import read_json, wait_for

from common.protocol import checkpoint as ckpt
from deploy.cluster import ACTOR_NICE, EVALUATOR_NICE

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("router", [False, True], ids=["peers", "router"])
def test_quadnav_up_smoke_ends_with_a_report_and_no_process_left(tmp_path, router):
    """Also with --router: a router process, every role its client; it is stopped last."""
    run_dir = tmp_path / "run"
    quadnav = Path(sys.executable).parent / "quadnav"
    override = tmp_path / "override.toml"  # --config reaches the learner and the actors
    override.write_text("flights = 4\ncheckpoint_every = 2\n")
    try:
        done = subprocess.run(
            [str(quadnav), "up", "--preset", "smoke", "--config", str(override), "--seed", "3",
             "--actors", "2", "--eval-flights", "4", "--run-dir", str(run_dir),
             *(["--router"] if router else [])],
            capture_output=True, text=True, timeout=300)
    finally:
        leftovers = processes_mentioning(str(run_dir))
        for pid in leftovers:  # never leave one behind, even when the assertion fails
            os.kill(pid, 9)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert leftovers == []
    endpoint = re.search(r"Zenoh: the (router|learner) on (tcp/\S+);", done.stdout)
    assert endpoint and endpoint.group(1) == ("router" if router else "learner"), done.stdout
    assert processes_mentioning(endpoint.group(2)) == []  # the router names no run directory
    logs = {p.stem for p in (run_dir / "logs").iterdir()}
    assert logs == {"learner", "actor-0", "actor-1", "evaluator"} | ({"router"} if router
                                                                    else set())
    if router:  # the learner does not listen: what the actors flew came through the router
        assert (f"Zenoh router listening on {endpoint.group(2)}"
                in (run_dir / "logs" / "router.log").read_text())
    assert [p.name for p in ckpt.list_checkpoints(run_dir)][:2] == ["flights-000002.pt",
                                                                     "flights-000004.pt"]
    assert "trained 4 flights in" in done.stdout
    report = json.loads((run_dir / "eval" / "report.json").read_text())
    final = ckpt.list_checkpoints(run_dir)[-1].resolve()
    assert str(final) in {str(Path(e["checkpoint"]).resolve()) for e in report["evaluations"]}
    assert (run_dir / "eval" / "fig3_collision.png").stat().st_size > 0
    # it ends by printing the evaluation table and where the report is
    assert "collision" in done.stdout and str(run_dir / "eval" / "report.md") in done.stdout


@pytest.mark.parametrize("content", ["flights = 'many'\n", "no_such_field = 1\n", "[broken"])
def test_a_bad_config_is_one_line_and_exit_2(tmp_path, content):
    bad = tmp_path / "bad.toml"
    bad.write_text(content)
    done = subprocess.run([str(Path(sys.executable).parent / "quadnav"), "up", "--config",
                           str(bad), "--run-dir", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.startswith("quadnav: error: ") and done.stderr.count("\n") == 1
    assert not (tmp_path / "run").exists()


def test_ctrl_c_stops_every_process_and_keeps_the_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    quadnav = Path(sys.executable).parent / "quadnav"
    up = subprocess.Popen([str(quadnav), "up", "--preset", "quickstart", "--eval-flights", "4",
                           "--run-dir", str(run_dir)], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: (s := read_json(run_dir / "learner_stats.json")) and s["env_steps"] > 0,
                 120, "training under way")
        priorities = role_niceness(run_dir)
        up.send_signal(signal.SIGINT)  # what Ctrl-C sends
        out, _ = up.communicate(timeout=90)
    finally:
        if up.poll() is None:
            up.kill()
        leftovers = processes_mentioning(str(run_dir))
        for pid in leftovers:
            os.kill(pid, 9)
    assert up.returncode == 130, out[-3000:]
    assert leftovers == []
    # the learner's updates go first, then the paced actors, then the following evaluator
    assert priorities == {"learner": 0, "actors": ACTOR_NICE, "evaluator": EVALUATOR_NICE}
    assert "interrupted" in out
    # the learner wrote its checkpoint on the way out
    assert ckpt.list_checkpoints(run_dir)


def role_niceness(run_dir: Path) -> dict[str, int]:
    """The nice value of each role `quadnav up` runs for `run_dir` (one value per role)."""
    learner = [pid for pid in processes_mentioning(str(run_dir))
               if "learner.main" in command_line(pid)]
    assert len(learner) == 1, learner
    namespace = command_line(learner[0]).split("--namespace ")[1].split()[0]
    found: dict[str, set[int]] = {}
    for pid in processes_mentioning(f"--namespace {namespace}"):
        args = command_line(pid)
        role = next((r for m, r in (("learner.main", "learner"), ("actors.main", "actors"),
                                    ("evaluator.main", "evaluator")) if m in args), None)
        if role is not None:
            found.setdefault(role, set()).add(niceness(pid))
    assert all(len(values) == 1 for values in found.values()), found
    return {role: values.pop() for role, values in found.items()}
