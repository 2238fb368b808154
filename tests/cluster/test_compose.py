"""The deployment files run as written: the compose file validates and its services run natively;
a router in the middle; two clusters on one Zenoh network stay apart."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from support.procs import BIN, last_json_line, start_command
from support.waits import long_run_config, stats_of, unique_namespace, wait_for

from common.protocol import checkpoint as ckpt
from common.runtime import free_port

ROOT = Path(__file__).resolve().parents[2]


COMPOSE = ROOT / "deploy" / "docker-compose.yml"


ZENOH = ROOT / "deploy" / "zenoh"


ZENOH_PORT = 7447  # the compose file's Zenoh port, and the learner's in its own namespace


def compose_config(env: dict[str, str]) -> dict:
    """`docker-compose config` of the file (it validates it), parsed.

    The YAML is read by the system Python's PyYAML, which the Debian docker-compose package
    depends on (so the test needs nothing more than docker-compose itself).
    """
    if not shutil.which("docker-compose"):
        pytest.skip("docker-compose is not installed (Debian: apt-get install docker-compose)")
    done = subprocess.run(["docker-compose", "-f", str(COMPOSE), "config"], capture_output=True,
                          text=True, timeout=60, env={**os.environ, **env})
    assert done.returncode == 0, f"docker-compose config rejects the file:\n{done.stderr}"
    interpreter = Path(os.path.realpath(shutil.which("docker-compose"))).read_text().split()[0]
    to_json = "import json, sys, yaml; print(json.dumps(yaml.safe_load(sys.stdin)))"
    parsed = subprocess.run([interpreter.removeprefix("#!"), "-c", to_json], input=done.stdout,
                            capture_output=True, text=True, timeout=60, check=True)
    return json.loads(parsed.stdout)


def native_argv(command: list[str], port: int, runs: Path) -> list[str]:
    """A service's command as this machine runs it: service names are 127.0.0.1, the Zenoh
    port a free one, the runs volume a temporary directory; `$$` is compose's escaped `$`."""
    out = []
    for arg in command:
        arg = arg.replace("$$", "$").replace("/runs/", f"{runs}/")
        for host in ("learner", "0.0.0.0"):
            arg = arg.replace(f"tcp/{host}:{ZENOH_PORT}", f"tcp/127.0.0.1:{port}")
        out.append(arg)
    return out


@pytest.fixture
def compose(tmp_path):
    ns = unique_namespace("compose")
    config = compose_config({"QUADNAV_PRESET": "smoke", "QUADNAV_NAMESPACE": ns,
                             "QUADNAV_RUN": "smoke", "QUADNAV_ACTORS": "2",
                             "QUADNAV_EVAL_FLIGHTS": "4"})
    return config, ns, tmp_path / "runs"


def test_compose_file_is_valid_and_complete(compose):
    config, _, _ = compose
    services = config["services"]
    assert {"learner", "actor", "evaluator"} <= set(services)
    assert services["actor"]["deploy"]["replicas"] == 2
    assert "runs" in config["volumes"]
    for name in ("learner", "actor", "evaluator"):
        assert any(v.startswith("runs:/runs") for v in services[name]["volumes"]), name
        assert services[name]["build"]["dockerfile"] == "deploy/Dockerfile"
    assert (ROOT / "deploy" / "Dockerfile").read_text().startswith("#")


@pytest.mark.slow
def test_compose_learner_and_actor_services_run_natively(compose, processes, tmp_path):
    config, ns, runs = compose
    services, port = config["services"], free_port()
    learner = start_command(processes, "learner",
                            native_argv(services["learner"]["command"], port, runs))
    actor_argv = native_argv(services["actor"]["command"], port, runs)
    assert actor_argv[:2] == ["sh", "-c"], "the actor service derives its id in a shell"
    # Replica 0 is given its id; replica 1 derives it from its address, as in a container
    # (a stand-in `hostname -i` answers with a compose-network address: 3 * 256 + 7 = 775).
    fake_bin = tmp_path / "fake-bin"
    fake_bin.mkdir()
    (fake_bin / "hostname").write_text("#!/bin/sh\necho 172.18.3.7\n")
    (fake_bin / "hostname").chmod(0o755)
    team = [
        start_command(processes, "actor-0", actor_argv, env={"ACTOR_ID": "0"}),
        start_command(processes, "actor-775", actor_argv,
                      env={"PATH": f"{fake_bin}{os.pathsep}{BIN}{os.pathsep}"
                                   f"{os.environ['PATH']}"}),
    ]
    run_dir = runs / "smoke"
    # The smoke preset trains 6 flights, then the learner stops by itself.
    done = wait_for(lambda: (s := stats_of(run_dir)) and set(s["actors"]) == {"0", "775"}
                    and s["weights_version"] > 1 and ckpt.list_checkpoints(run_dir) and s,
                    120, "both actors' transitions, new weights and a checkpoint")
    assert done["messages_rejected"] == 0
    assert ckpt.load_checkpoint(ckpt.list_checkpoints(run_dir)[-1])["flights"] >= 1
    for actor in team:
        assert processes.stop(actor) == 0
        assert last_json_line(processes.output(actor))["transitions_sent"] > 0
    assert processes.stop(learner) == 0


@pytest.mark.slow
def test_compose_evaluator_service_runs_natively(compose, processes):
    if importlib.util.find_spec("evaluator.main") is None or not (BIN / "evaluator").exists():
        pytest.skip("the evaluator (evaluator/main.py and its console script) is not "
                    "written yet; its compose service cannot be run")
    config, ns, runs = compose
    services, port = config["services"], free_port()
    learner = start_command(processes, "learner",
                            native_argv(services["learner"]["command"], port, runs))
    evaluator = start_command(processes, "evaluator",
                              native_argv(services["evaluator"]["command"], port, runs))
    actor = start_command(processes, "actor", native_argv(services["actor"]["command"], port,
                                                          runs), env={"ACTOR_ID": "0"})
    run_dir = runs / "smoke"
    wait_for(lambda: ckpt.list_checkpoints(run_dir), 120, "a checkpoint")
    wait_for(lambda: evaluator.poll() is not None or list(run_dir.rglob("report.json")), 180,
             "the evaluator's first report")
    assert evaluator.poll() is None, processes.output(evaluator, "err")[-2000:]
    for proc in (actor, evaluator, learner):
        assert processes.stop(proc) == 0


@pytest.mark.slow
def test_learner_as_router_with_client_actors(processes, tmp_path):
    """deploy/zenoh/router.json5 for the learner, client.json5 for the actors (docs)."""
    ns, run_dir, port = unique_namespace(), tmp_path / "run", free_port()
    common = ["--preset", "smoke", "--config", str(long_run_config(tmp_path)),
              "--namespace", ns]
    learner = processes.start("learner", "learner", "--run-dir", str(run_dir), "--zenoh-config",
                              str(ZENOH / "router.json5"), "--listen",
                              f"tcp/127.0.0.1:{port}", *common)
    team = [processes.start(f"actor-{i}", "actor", "--id", str(i), "--zenoh-config",
                            str(ZENOH / "client.json5"), "--connect", f"tcp/127.0.0.1:{port}",
                            *common) for i in range(2)]
    wait_for(lambda: (s := stats_of(run_dir)) and s["actors_alive"] == 2
             and all(s["actors"].get(str(i), {}).get("weights_version", -1) >= 1
                     for i in range(2)), 120, "both client actors flying the router's weights")
    sent = 0
    for actor in team:
        assert processes.stop(actor) == 0
        sent += last_json_line(processes.output(actor))["transitions_sent"]
    final = wait_for(lambda: (s := stats_of(run_dir)) and s["transitions_received"] == sent
                     and s, 30, f"the learner to receive all {sent} transitions")
    assert final["transitions_lost"] == final["messages_rejected"] == 0
    assert processes.stop(learner) == 0


@pytest.mark.slow
def test_client_waiting_for_its_router_stops_on_sigterm(processes):
    """A client actor whose router is not up retries; SIGTERM (or Ctrl-C) still stops it."""
    actor = processes.start("actor", "actor", "--id", "0", "--preset", "smoke",
                            "--zenoh-config", str(ZENOH / "client.json5"), "--connect",
                            f"tcp/127.0.0.1:{free_port()}", "--namespace", unique_namespace())
    wait_for(lambda: "no Zenoh router reachable yet" in processes.output(actor, "err"), 60,
             "the actor to wait for its router")
    assert processes.stop(actor, timeout=10) == 0
    assert "stopped before a Zenoh router was reached" in processes.output(actor, "err")


@pytest.mark.slow
def test_two_namespaces_on_one_zenoh_network_stay_apart(processes, tmp_path):
    """Cluster A and cluster B share one Zenoh network (B's learner connects to A's) and the
    same actor id 0; each learner receives exactly its own actor's transitions."""
    ns = {"a": unique_namespace("a"), "b": unique_namespace("b")}
    port = {"a": free_port(), "b": free_port()}
    config = str(long_run_config(tmp_path))
    learners, actors = {}, {}
    for c in ("a", "b"):
        extra = ["--connect", f"tcp/127.0.0.1:{port['a']}"] if c == "b" else []
        learners[c] = processes.start(
            f"learner-{c}", "learner", "--run-dir", str(tmp_path / c), "--listen",
            f"tcp/127.0.0.1:{port[c]}", *extra, "--preset", "smoke", "--config", config,
            "--namespace", ns[c])
    for c in ("a", "b"):
        actors[c] = processes.start(
            f"actor-{c}", "actor", "--id", "0", "--connect", f"tcp/127.0.0.1:{port[c]}",
            "--preset", "smoke", "--config", config, "--namespace", ns[c])
    for c in ("a", "b"):
        wait_for(lambda c=c: (s := stats_of(tmp_path / c)) and s["actors_alive"] == 1
                 and s["weights_version"] > 2 and s, 120, f"cluster {c} training")
    sent = {}
    for c in ("a", "b"):
        assert processes.stop(actors[c]) == 0
        sent[c] = last_json_line(processes.output(actors[c]))["transitions_sent"]
    for c in ("a", "b"):
        final = wait_for(lambda c=c: (s := stats_of(tmp_path / c))
                         and s["transitions_received"] == sent[c] and s, 30,
                         f"learner {c} to receive its actor's {sent[c]} transitions")
        # Anything from the other cluster's actor 0 would show up here: more transitions,
        # a sequence restart (lost/dropped), or rejected messages.
        assert final["transitions_lost"] == final["transitions_dropped"] == 0
        assert final["messages_rejected"] == 0
        assert set(final["actors"]) == {"0"}
        assert final["actors"]["0"]["received"] == sent[c]
    for c in ("a", "b"):
        assert processes.stop(learners[c]) == 0
