"""Cut the network between an actor and the learner for a while: both recover by themselves."""

from __future__ import annotations

import time

import pytest
from support.procs import BIN, last_json_line, start_command
from support.waits import long_run_config, stats_of, unique_namespace, wait_for

pytestmark = pytest.mark.slow

ZENOH_PORT = 7447  # the learner's port inside its own network namespace


def test_partition_between_actor_and_learner_heals_by_itself(hosts, processes, tmp_path):
    ns, run_dir = unique_namespace(), tmp_path / "run"
    common = ["--preset", "smoke", "--config", str(long_run_config(tmp_path)),
              "--namespace", ns]
    learner = start_command(processes, "learner", hosts.exec_argv(
        hosts.hub, str(BIN / "learner"), "--run-dir", str(run_dir),
        "--listen", f"tcp/0.0.0.0:{ZENOH_PORT}", *common))
    host_of, team = {}, {}
    for i in range(2):
        host_of[i] = hosts.add_host(f"actor{i}")
        team[i] = start_command(processes, f"actor-{i}", hosts.exec_argv(
            host_of[i], str(BIN / "actor"), "--id", str(i),
            "--connect", f"tcp/{hosts.hub_address(host_of[i])}:{ZENOH_PORT}", *common))
    wait_for(lambda: (s := stats_of(run_dir)) and s["actors_alive"] == 2
             and all(s["actors"].get(str(i), {}).get("weights_version", -1) >= 1
                     for i in range(2)) and s, 120, "both actors flying the learner's weights")
    hosts.set_link(host_of[0], up=False)
    time.sleep(15)  # the scenario: actor 0's cable is out for 15 s
    cut = stats_of(run_dir)
    hosts.set_link(host_of[0], up=True)
    try:
        healed = wait_for(lambda: (s := stats_of(run_dir)) and s["actors_alive"] == 2
                          and s["actors"]["0"]["received"] > cut["actors"]["0"]["received"]
                          and s["actors"]["0"]["weights_version"] > cut["weights_version"]
                          and s, 90,
                          "actor 0's transitions to arrive again and its weights to advance")
    except AssertionError as e:
        s = stats_of(run_dir) or {}
        raise AssertionError(f"{e}; at the cut: v{cut['weights_version']} {cut['actors']}; "
                             f"now: v{s.get('weights_version')} alive "
                             f"{s.get('actors_alive_ids')} {s.get('actors')}") from None
    assert healed["actors"]["1"]["received"] > cut["actors"]["1"]["received"]
    assert all(p.poll() is None for p in (learner, *team.values())), "a process restarted"
    sent = {}
    for i, actor in team.items():
        assert processes.stop(actor) == 0
        sent[i] = last_json_line(processes.output(actor))["transitions_sent"]

    def accounted():
        """Every transition sent is received or lost. (The learner counts a *dropped*
        transition, one that arrived after its episode's start was lost, in `received` too:
        tests/test_service_inprocess.py pins that.)"""
        s = stats_of(run_dir)
        if not s:
            return None
        per = {i: s["actors"][str(i)] for i in team}
        ok = all(t["received"] + t["lost"] == sent[i] and t["dropped"] <= t["received"]
                 for i, t in per.items())
        total = s["transitions_received"] + s["transitions_lost"] == sum(sent.values())
        return ok and total and s

    try:
        wait_for(accounted, 60, f"every transition sent ({sent}) to be received or lost")
    except AssertionError as e:
        s = stats_of(run_dir) or {}
        raise AssertionError(f"{e}; learner: {s.get('actors')}") from None
    assert processes.stop(learner) == 0
