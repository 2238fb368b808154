"""The `evaluator` command as users run it: a run directory end to end, one line and exit 2 for a
bad checkpoint."""

from __future__ import annotations

import json
import math
import shutil
import subprocess

from support.evaluations import REPORT_KEYS, bad_checkpoints
from support.procs import BIN

from evaluator import report


def test_command_exits_2_with_one_line_and_no_traceback(smoke_run_dir, tmp_path):
    bad_checkpoints(smoke_run_dir / "checkpoints" / "flights-000003.pt", tmp_path)
    (tmp_path / "empty-run").mkdir()
    cases = {"truncated.pt": "truncated.pt", "wrong-shape.pt": "does not match QNetwork",
             "empty-run": "no checkpoints in"}
    procs = {name: subprocess.Popen([str(BIN / "evaluator"), "--ckpt", str(tmp_path / name)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name in cases}  # in parallel: each pays the interpreter's start-up
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, (name, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and cases[name] in lines[0] and "Traceback" not in err, err


def test_evaluate_a_run_directory_end_to_end(smoke_run_dir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run_dir / "checkpoints", run / "checkpoints")
    done = subprocess.run([str(BIN / "evaluator"), "--ckpt", str(run), "--flights", "8",
                           "--workers", "1", "--no-progress"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    data = json.loads((run / "eval" / "report.json").read_text())
    assert REPORT_KEYS <= set(data)
    trained = [e["flights_trained"] for e in data["evaluations"]]
    assert trained == sorted(trained) and trained[:2] == [3, 6]
    assert data["flights_trained"] == trained[-1] and data["flights"] == 8
    for e in data["evaluations"]:
        assert math.isclose(e["collision_rate"] + e["success_rate"] + e["timeout_rate"], 1.0)
        assert 0 <= e["collision_rate"] <= 1 and e["steps_mean"] >= 1
        assert (e["camera"], e["max_steps"], e["workers"]) == ("fast", 40, 1)
        assert e["flights_per_s"] > 0 and e["checkpoint"].startswith(str(run.resolve()))
    assert "flights-000003.pt" in done.stdout and "collision %" in done.stdout
    assert str(run / "eval" / "report.json") in done.stdout
    for name in ("report.md", report.FIG3, report.FIG4):
        assert (run / "eval" / name).stat().st_size > 0
