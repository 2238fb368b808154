"""Learner and actors on separate machines: each in its own Linux network namespace, joined by
veth pairs."""

from __future__ import annotations

from pathlib import Path

import pytest
from support.procs import BIN, last_json_line, start_command
from support.waits import long_run_config, stats_of, unique_namespace, wait_for

from common.protocol import checkpoint as ckpt

ZENOH = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
ZENOH_PORT = 7447  # the learner's port in its own namespace


@pytest.mark.slow
def test_learner_and_actors_on_separate_hosts(hosts, processes, tmp_path):
    """Learner on host A (the hub namespace), actors on B and C, over veth."""
    ns, run_dir = unique_namespace(), tmp_path / "run"
    common = ["--preset", "smoke", "--config", str(long_run_config(tmp_path)),
              "--namespace", ns, "--zenoh-config", str(ZENOH / "peer.json5")]
    learner = start_command(processes, "learner", hosts.exec_argv(
        hosts.hub, str(BIN / "learner"), "--run-dir", str(run_dir),
        "--listen", f"tcp/0.0.0.0:{ZENOH_PORT}", *common))
    team = []
    for i in range(2):
        host = hosts.add_host(f"actor{i}")
        team.append(start_command(processes, f"actor-{i}", hosts.exec_argv(
            host, str(BIN / "actor"), "--id", str(i),
            "--connect", f"tcp/{hosts.hub_address(host)}:{ZENOH_PORT}", *common)))
    running = wait_for(lambda: (s := stats_of(run_dir)) and s["actors_alive"] == 2
                       and s["weights_version"] > 2 and ckpt.list_checkpoints(run_dir) and s,
                       120, "both actors alive, training and a checkpoint")
    assert running["actors_alive_ids"] == [0, 1]
    assert all(running["actors"][str(i)]["received"] > 0 for i in range(2))
    assert all(running["actors"][str(i)]["weights_version"] >= 1 for i in range(2))
    ckpt.load_checkpoint(ckpt.list_checkpoints(run_dir)[-1])
    sent = 0
    for actor in team:
        assert processes.stop(actor) == 0
        sent += last_json_line(processes.output(actor))["transitions_sent"]
    wait_for(lambda: (s := stats_of(run_dir)) and s["transitions_received"]
             + s["transitions_lost"] == sent, 30,
             f"the learner to account for all {sent} transitions")
    assert processes.stop(learner) == 0
