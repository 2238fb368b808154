"""The real thing: `learner` and two `actor` processes over Zenoh on loopback."""

from __future__ import annotations

import json
import signal

import pytest
from support.waits import stats_of, unique_namespace, wait_for

from common.protocol import checkpoint as ckpt
from common.runtime import free_port

pytestmark = pytest.mark.slow


def start_cluster(processes, tmp_path, namespace, port):
    config = tmp_path / "long.toml"
    config.write_text("flights = 1000000\n")  # keep training until the test stops it
    common = ["--preset", "smoke", "--config", str(config), "--namespace", namespace]
    endpoint = f"tcp/127.0.0.1:{port}"
    learner = processes.start("learner", "learner", "--run-dir", str(tmp_path / "run"),
                              "--listen", endpoint, *common)
    team = [processes.start(f"actor-{i}", "actor", "--id", str(i),
                            "--connect", endpoint, *common) for i in range(2)]
    return learner, team


def test_learner_and_two_actors_over_zenoh(processes, tmp_path):
    ns, port = unique_namespace(), free_port()
    learner, team = start_cluster(processes, tmp_path, ns, port)
    wait_for(lambda: ckpt.list_checkpoints(tmp_path / "run"), 120, "a checkpoint")
    running = wait_for(lambda: (s := stats_of(tmp_path / "run")) and s["actors_alive"] == 2
                       and s["weights_version"] > 1 and s, 60, "both actors alive, weights > 1")
    assert running["actors_alive_ids"] == [0, 1]
    sent = 0
    for actor in team:
        assert processes.stop(actor) == 0
        sent += json.loads(processes.output(actor).strip().splitlines()[-1])["transitions_sent"]
    final = wait_for(lambda: (s := stats_of(tmp_path / "run")) and s["transitions_received"] == sent
                     and s, 30, f"the learner to have received all {sent} transitions sent")
    assert final["transitions_lost"] == 0
    assert final["transitions_dropped"] == 0
    assert final["messages_rejected"] == 0
    assert final["weights_version"] > 1
    wait_for(lambda: stats_of(tmp_path / "run")["actors_alive"] == 0, 30, "the actors to leave")
    assert processes.stop(learner) == 0


def test_learner_restart_with_resume_and_actors_carry_on(processes, tmp_path):
    ns, port = unique_namespace(), free_port()
    learner, team = start_cluster(processes, tmp_path, ns, port)
    wait_for(lambda: (s := stats_of(tmp_path / "run")) and s["weights_version"] > 2
             and s["actors_alive"] == 2 and ckpt.list_checkpoints(tmp_path / "run"), 120,
             "training under way with a checkpoint")
    assert processes.stop(learner, signal.SIGTERM) == 0  # writes its final checkpoint
    before = ckpt.load_checkpoint(ckpt.list_checkpoints(tmp_path / "run")[-1])["counters"]
    # the actors are not restarted; a resumed learner continues the counters
    resumed = processes.start("learner-resumed", "learner", "--run-dir", str(tmp_path / "run"),
                              "--listen", f"tcp/127.0.0.1:{port}", "--resume", "--preset",
                              "smoke", "--config", str(tmp_path / "long.toml"),
                              "--namespace", ns)
    first = wait_for(lambda: (s := stats_of(tmp_path / "run")) and s["pid"] == resumed.pid
                     and s, 60, "the resumed learner's first stats")
    assert first["env_steps"] >= before["env_steps"]
    assert first["flights"] >= before["flights"]
    assert first["updates"] >= before["updates"]
    assert first["weights_version"] > before["weights_version"]
    after = wait_for(lambda: _resumed_and_actors_updated(tmp_path, before), 120,
                     "the resumed learner to train and both actors to fly its new weights")
    assert after["updates"] > before["updates"]
    assert all(p.poll() is None for p in team), "an actor died during the learner restart"


def _resumed_and_actors_updated(tmp_path, before):
    s = stats_of(tmp_path / "run")
    if not s or s["weights_version"] <= before["weights_version"] + 1:
        return None
    versions = [s["actors"].get(str(i), {}).get("weights_version", -1) for i in range(2)]
    if all(v > before["weights_version"] for v in versions) and s["actors_alive"] == 2:
        return s
    return None
