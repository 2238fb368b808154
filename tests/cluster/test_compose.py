"""The deployment files run as written: the compose file validates and its services run natively;
a router in the middle; two clusters on one Zenoh network stay apart; and the compose cluster
runs in Docker, from an image deploy/build-image.sh builds without a registry."""

from __future__ import annotations

import contextlib
import re
import shutil
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from support.docker import (
    Compose,
    Engine,
    compose_config,
    docker_engine,
    parse_yaml,
    unavailable,
)
from support.evaluations import REPORT_KEYS
from support.procs import last_json_line, start_command
from support.waits import long_run_config, read_json, stats_of, unique_namespace, wait_for

from common.protocol import checkpoint as ckpt
from common.runtime import free_port

ROOT = Path(__file__).resolve().parents[2]


COMPOSE = ROOT / "deploy" / "docker-compose.yml"
ROUTER_COMPOSE = ROOT / "deploy" / "docker-compose.router.yml"


ZENOH = ROOT / "deploy" / "zenoh"


ZENOH_PORT = 7447  # the compose file's Zenoh port, and the learner's in its own namespace
METRICS_PORT = 9100  # the compose file's --metrics-port, which its healthchecks ask


def native_argv(command: list[str], port: int, runs: Path,
                metrics_port: int | None = None) -> list[str]:
    """A service's command as this machine runs it: service names are 127.0.0.1, the Zenoh
    port a free one, the metrics port `metrics_port` (default a free one), the runs volume a
    temporary directory; `$$` is compose's escaped `$`."""
    out: list[str] = []
    for arg in command:
        arg = arg.replace("$$", "$").replace("/runs/", f"{runs}/")
        arg = arg.replace("/opt/quadnav/", f"{ROOT}/")  # the image's copy of the repository
        for host in ("learner", "router", "0.0.0.0"):
            arg = arg.replace(f"tcp/{host}:{ZENOH_PORT}", f"tcp/127.0.0.1:{port}")
        if out and out[-1] == "--metrics-port":
            assert arg == str(METRICS_PORT), "every service serves its metrics on one port"
            arg = str(metrics_port or free_port())
        out.append(arg)
    return out


def health(port: int) -> int:
    """The HTTP status of a native service's `/health` (0: not answering)."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5) as reply:
            return reply.status
    except urllib.error.HTTPError as e:
        return e.code
    except urllib.error.URLError:
        return 0


SMOKE_ENV = {"QUADNAV_RUN": "smoke", "QUADNAV_PRESET": "smoke", "QUADNAV_ACTORS": "2",
             "QUADNAV_EVAL_FLIGHTS": "4"}


@pytest.fixture
def compose(tmp_path):
    ns = unique_namespace("compose")
    config = compose_config(COMPOSE, env={**SMOKE_ENV, "QUADNAV_NAMESPACE": ns})
    return config, ns, tmp_path / "runs"


def without_topology(command: list[str]) -> list[str]:
    """A service's command without its Zenoh endpoints and Zenoh config file."""
    out, skip = [], False
    for arg in command:
        if skip:
            skip = False
        elif arg in ("--listen", "--connect", "--zenoh-config"):
            skip = True
        else:
            out.append(arg)
    return out


def test_router_compose_file_differs_from_the_base_only_in_the_topology(compose):
    """deploy/docker-compose.router.yml: a router publishing the Zenoh port, every role its
    client; otherwise each service is the base file's, so the two cannot drift apart."""
    base = compose[0]["services"]
    routed = compose_config(ROUTER_COMPOSE, env={**SMOKE_ENV, "QUADNAV_NAMESPACE": compose[1]})
    services = routed["services"]
    assert set(services) == set(base) | {"router"}
    router = services["router"]
    assert router["command"][:2] == ["quadnav", "router"]
    assert router["ports"] == base["learner"]["ports"]
    assert router["command"][router["command"].index("--listen") + 1] == "tcp/0.0.0.0:7447"
    assert "--exit-when-idle" in router["command"]  # `up` returns once the run is done
    for name in base:
        ours, theirs = dict(services[name]), dict(base[name])
        command = ours.pop("command")
        assert without_topology(command) == without_topology(theirs.pop("command")), name
        i = command.index("--zenoh-config")
        assert command[i + 1] == "/opt/quadnav/deploy/zenoh/client.json5", name
        assert (ROOT / "deploy" / "zenoh" / "client.json5").is_file()
        assert command[command.index("--connect") + 1] == "tcp/router:7447", name
        assert "--listen" not in command, name
        assert list(ours.pop("depends_on")) == ["router"], name
        theirs.pop("depends_on", None)
        theirs.pop("ports", None)
        assert ours == theirs, name


def test_prometheus_scrapes_every_service_that_serves_metrics(compose):
    scraped = set()
    for job in parse_yaml((ROOT / "deploy" / "prometheus.yml").read_text())["scrape_configs"]:
        scraped |= {t.split(":")[0] for c in job.get("static_configs", []) for t in c["targets"]}
        scraped |= {n for c in job.get("dns_sd_configs", []) for n in c["names"]}
    for file in (COMPOSE, ROUTER_COMPOSE):
        services = compose_config(file, env={**SMOKE_ENV, "QUADNAV_NAMESPACE": compose[1]})
        serving = {name for name, service in services["services"].items()
                   if "--metrics-port" in service["command"]}
        assert serving and serving <= scraped, (file.name, serving - scraped)


def test_compose_file_is_valid_and_complete(compose):
    config, _, _ = compose
    services = config["services"]
    assert {"learner", "actor", "evaluator"} <= set(services)
    assert services["actor"]["deploy"]["replicas"] == 2
    assert "runs" in config["volumes"]
    for name in ("learner", "actor", "evaluator"):
        assert any(v.startswith("runs:/runs") for v in services[name]["volumes"]), name
        assert services[name]["build"]["dockerfile"] == "deploy/Dockerfile"
        command = services[name]["command"]
        assert command[command.index("--metrics-port") + 1] == str(METRICS_PORT), name
        assert f"127.0.0.1:{METRICS_PORT}/health" in " ".join(
            services[name]["healthcheck"]["test"]), name
    assert (ROOT / "deploy" / "Dockerfile").read_text().startswith("#")


@pytest.mark.slow
def test_compose_learner_and_actor_services_run_natively(compose, processes, tmp_path):
    config, ns, runs = compose
    services, port = config["services"], free_port()
    metrics, long_run = free_port(), str(long_run_config(tmp_path))

    def argv(service: str, metrics_port: int | None = None) -> list[str]:
        """The service's command, training until the test stops it (QUADNAV_CONFIG)."""
        out = native_argv(services[service]["command"], port, runs, metrics_port)
        out[out.index("--config") + 1] = long_run
        return out

    actor_argv = argv("actor")
    assert actor_argv[0] == "actor" and "--id" not in actor_argv, \
        "replicas of one service are identical: each actor makes its own id"
    team = [start_command(processes, f"actor-{i}", argv("actor")) for i in range(2)]
    learner = start_command(processes, "learner", argv("learner", metrics))
    run_dir = runs / "smoke"
    done = wait_for(lambda: (s := stats_of(run_dir)) and len(s["actors"]) == 2
                    and s["weights_version"] > 1 and ckpt.list_checkpoints(run_dir) and s,
                    120, "both actors' transitions, new weights and a checkpoint")
    assert done["messages_rejected"] == 0
    assert health(metrics) == 200  # what the compose healthcheck asks
    assert ckpt.load_checkpoint(ckpt.list_checkpoints(run_dir)[-1])["flights"] >= 1
    ids = set()
    for actor in team:
        assert processes.stop(actor) == 0
        summary = last_json_line(processes.output(actor))
        assert summary["transitions_sent"] > 0
        ids.add(str(summary["actor"]))
    assert len(ids) == 2 and ids <= set(stats_of(run_dir)["actors"])
    assert processes.stop(learner) == 0


@pytest.mark.slow
def test_compose_evaluator_service_runs_natively(compose, processes):
    """The three services' commands end by themselves when the run is trained, the
    evaluator's report written."""
    config, ns, runs = compose
    services, port = config["services"], free_port()
    learner = start_command(processes, "learner",
                            native_argv(services["learner"]["command"], port, runs))
    evaluator = start_command(processes, "evaluator",
                              native_argv(services["evaluator"]["command"], port, runs))
    actor = start_command(processes, "actor", native_argv(services["actor"]["command"], port,
                                                          runs))
    run_dir = runs / "smoke"
    for proc in (actor, learner, evaluator):
        wait_for(lambda proc=proc: proc.poll() is not None, 240,
                 f"the {proc.name} to end by itself")
        assert proc.returncode == 0, processes.output(proc, "err")[-2000:]
    report = read_json(run_dir / "eval" / "report.json")
    assert report and [Path(e["checkpoint"]).name for e in report["evaluations"]] == [
        p.name for p in ckpt.list_checkpoints(run_dir)]


@pytest.mark.slow
def test_router_compose_services_run_natively_and_end_by_themselves(processes, tmp_path):
    """The router file's four services, as native processes: trained, evaluated, and the
    router follows the others out once its last client has left."""
    ns, runs, port = unique_namespace("routed"), tmp_path / "runs", free_port()
    services = compose_config(ROUTER_COMPOSE, env={**SMOKE_ENV,
                                                   "QUADNAV_NAMESPACE": ns})["services"]
    procs = {name: start_command(processes, name,
                                 native_argv(services[name]["command"], port, runs))
             for name in ("router", "learner", "evaluator", "actor")}
    for name, proc in procs.items():
        wait_for(lambda proc=proc: proc.poll() is not None, 240, f"the {name} to end by itself")
        assert proc.returncode == 0, processes.output(proc, "err")[-2000:]
    assert "every client left" in processes.output(procs["router"], "err")
    report = read_json(runs / "smoke" / "eval" / "report.json")
    assert report and [Path(e["checkpoint"]).name for e in report["evaluations"]] == [
        p.name for p in ckpt.list_checkpoints(runs / "smoke")]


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


# --- the cluster in Docker -----------------------------------------------------------------
# The image is built with deploy/build-image.sh (a debootstrap base where no registry can be
# reached, the local CPU-only torch wheel), once per session's engine; each test then runs the
# compose file as shipped in a project of its own, and removes it with `down -v`.

BUILD_IMAGE = ROOT / "deploy" / "build-image.sh"

BUILD_TIMEOUT_S = 1800
"""A first build: debootstrap (~1 min) and the dependencies' wheels (~3 min on 2 cores)."""

RUN = "smoke"  # QUADNAV_RUN: the run directory in the volume
RUN_DIR = f"/runs/{RUN}"

CHECKPOINT_LOGGED = re.compile(r"checkpoint \S*/flights-(\d+)\.pt")
RESUMED_LOGGED = re.compile(r"resumed from \S+: (\d+) flights")


@pytest.fixture(scope="module")
def engine() -> Iterator[Engine]:
    """The Docker engine of this module's cluster tests (started here if none runs)."""
    with docker_engine() as running:
        yield running


@pytest.fixture(scope="module")
def image(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> str:
    """quadnav:latest, built by deploy/build-image.sh (what the compose file runs)."""
    if not shutil.which("docker-compose"):
        unavailable("docker-compose is not installed (Debian: apt-get install docker-compose)")
    log = tmp_path_factory.mktemp("image") / "build.log"
    started = time.monotonic()
    with open(log, "w") as out:
        try:
            done = subprocess.run(["bash", str(BUILD_IMAGE)], stdout=out,
                                  stderr=subprocess.STDOUT, env=engine.env,
                                  timeout=BUILD_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"deploy/build-image.sh took over {BUILD_TIMEOUT_S} s:\n"
                        f"{log.read_text()[-3000:]}")
    assert done.returncode == 0, f"deploy/build-image.sh failed:\n{log.read_text()[-3000:]}"
    print(f"image built in {time.monotonic() - started:.0f} s:\n"
          + "\n".join(line for line in log.read_text().splitlines()
                      if line.startswith("build-image:")))
    return "quadnav:latest"


@contextlib.contextmanager
def compose_project(engine: Engine, file: Path, tmp_path: Path) -> Iterator[Compose]:
    """A compose project of `file`: smoke preset, 2 actors, 2 test flights per checkpoint,
    its own namespace and a free host port; `down -v` at the end."""
    project = unique_namespace("qn")
    env = {"QUADNAV_PRESET": "smoke", "QUADNAV_ACTORS": "2", "QUADNAV_RUN": RUN,
           "QUADNAV_NAMESPACE": project, "QUADNAV_EVAL_FLIGHTS": "2",
           "QUADNAV_PORT": str(free_port())}
    logs = tmp_path / "logs"
    logs.mkdir()
    project_compose = Compose(engine, file, project, env, logs)
    try:
        yield project_compose
    finally:
        project_compose.down()
        for log in sorted(logs.iterdir()):  # shown when the test failed
            print(f"----- {log.name} (tail) -----\n{log.read_text()[-3000:]}")


@pytest.fixture
def cluster(engine: Engine, image: str, tmp_path: Path) -> Iterator[Compose]:
    """deploy/docker-compose.yml as a compose project (`compose_project`)."""
    with compose_project(engine, COMPOSE, tmp_path) as project:
        yield project


def logged_checkpoints(text: str) -> list[str]:
    """The checkpoints a learner's log says it wrote, in order (the final one may rewrite the
    last one's file)."""
    return list(dict.fromkeys(f"flights-{m.group(1)}.pt" for m in CHECKPOINT_LOGGED.finditer(text)))


def assert_removed(cluster: Compose) -> None:
    """After `down -v`: none of the project's containers, networks or volumes is left."""
    assert cluster.containers() == []
    assert cluster.volumes() == []
    assert cluster.networks() == []


@pytest.mark.slow
@pytest.mark.docker
def test_compose_cluster_in_docker_runs_to_its_end(cluster: Compose) -> None:
    """`docker-compose up` returns by itself: the learner trains the smoke preset's flights,
    the actors leave, the evaluator evaluates every checkpoint and writes its report into the
    volume, and every container exits 0. The learner started again on the finished run says
    so and exits 0; `down -v` leaves nothing."""
    up = cluster.run("up", "--no-build", "--no-color", timeout=600)
    assert up.returncode == 0
    services = {s: cluster.containers(s) for s in ("learner", "actor", "evaluator")}
    assert [len(services[s]) for s in services] == [1, 2, 1], services
    for service, ids in services.items():
        for cid in ids:
            state = cluster.state(cid)
            assert (state["Running"], state["ExitCode"], state["RestartCount"]) == (
                False, 0, 0), f"{service} {cid}: {state}"
    learner, evaluator = services["learner"][0], services["evaluator"][0]
    learner_log = cluster.logs(learner)
    written = logged_checkpoints(learner_log)
    assert written, learner_log[-2000:]
    assert "run finished" in learner_log
    report = cluster.read_json(evaluator, f"{RUN_DIR}/eval/report.json")
    assert report is not None, "no report.json in the volume"
    assert REPORT_KEYS <= set(report)
    assert [Path(e["checkpoint"]).name for e in report["evaluations"]] == written, \
        cluster.logs(evaluator)[-3000:]
    assert {e["flights"] for e in report["evaluations"]} == {2}
    assert cluster.engine.read_file(evaluator, f"{RUN_DIR}/eval/report.md")
    stats = cluster.read_json(learner, f"{RUN_DIR}/learner_stats.json")
    assert stats and len(stats["actors"]) == 2 and stats["transitions_lost"] == 0

    again = cluster.run("up", "--no-build", "--no-color", "learner", timeout=180)
    assert again.returncode == 0
    assert cluster.state(learner)["ExitCode"] == 0
    assert "finished already" in cluster.logs(learner)

    cluster.down()
    assert_removed(cluster)


@pytest.mark.slow
@pytest.mark.docker
def test_compose_cluster_in_docker_survives_killed_actor_and_learner(
        cluster: Compose, tmp_path: Path) -> None:
    """A run longer than the test (QUADNAV_CONFIG in the volume): `docker kill` on an actor
    leaves the learner training on the other one; `docker kill` on the learner and
    `docker-compose up -d learner` resume it from its last checkpoint, and the actor left
    carries on with it; `stop` ends both with exit 0; `down -v` leaves nothing. (The evaluator
    is the first test's: here it would only compete for the cores.)"""
    engine = cluster.engine
    config = long_run_config(tmp_path).read_text()
    cluster.env["QUADNAV_CONFIG"] = "/runs/long.toml"
    cluster.run("run", "--rm", "--no-deps", "-T", "learner", "sh", "-c",
                'printf "%s" "$0" > /runs/long.toml', config)
    cluster.run("up", "-d", "--no-build", "learner", "actor")
    learner, actors = cluster.container("learner"), cluster.containers("actor")
    assert len(actors) == 2

    def stats(since: float = 0.0) -> dict | None:
        """The learner's stats, once written after `since` (time.time())."""
        s = cluster.read_json(learner, f"{RUN_DIR}/learner_stats.json")
        return s if s and s["time"] > since else None

    wait_for(lambda: (s := stats()) and s["actors_alive"] == 2 and s["flights"] >= 3
             and logged_checkpoints(cluster.logs(learner)), 240,
             "both actors training and a first checkpoint", period=1)
    for cid in (learner, *actors):  # the healthchecks ask /health
        wait_for(lambda cid=cid: cluster.state(cid).get("Health", {}).get("Status")
                 == "healthy", 120, f"{cid} to be healthy", period=1)

    # An actor killed: the learner trains on with the other.
    killed_at = time.time()
    engine.docker("kill", actors[0])
    assert cluster.wait_exited(actors[0], 30)["ExitCode"] == 137
    base = wait_for(lambda: stats(killed_at), 30, "stats after the kill", period=0.5)
    trained_on = wait_for(
        lambda: (s := stats()) and s["actors_alive"] == 1
        and s["transitions_received"] >= base["transitions_received"] + 64
        and s["flights"] >= base["flights"] + 2 and s, 180,
        "the learner to train on with one actor", period=1)
    assert trained_on["transitions_lost"] == 0
    state = cluster.state(learner)
    assert state["Running"] and state["RestartCount"] == 0

    # The learner killed, then started again: it resumes from its last checkpoint.
    engine.docker("kill", learner)
    assert cluster.wait_exited(learner, 30)["ExitCode"] == 137
    last = logged_checkpoints(cluster.logs(learner))[-1]
    restarted_at = time.time()
    cluster.run("up", "-d", "--no-build", "learner")
    learner = cluster.container("learner")
    resumed = wait_for(lambda: RESUMED_LOGGED.search(cluster.logs(learner)), 120,
                       "the learner to say it resumed", period=1)
    resumed_flights = int(resumed.group(1))
    assert resumed_flights >= int(last.removeprefix("flights-").removesuffix(".pt")) >= 3
    first = wait_for(lambda: stats(restarted_at), 60, "the resumed learner's stats", period=1)
    assert first["flights"] >= resumed_flights
    wait_for(lambda: (s := stats(restarted_at)) and s["actors_alive"] == 1
             and s["flights"] >= resumed_flights + 2, 180,
             "the resumed learner to train with the actor left", period=1)
    assert cluster.state(actors[1])["Running"] and cluster.state(actors[1])["RestartCount"] == 0

    cluster.run("stop", "-t", "60", timeout=180)
    for cid in (learner, actors[1]):
        assert cluster.state(cid)["ExitCode"] == 0, cluster.logs(cid)[-2000:]
    cluster.down()
    assert_removed(cluster)


@pytest.mark.slow
@pytest.mark.docker
def test_router_compose_cluster_in_docker_runs_to_its_end(engine: Engine, image: str,
                                                          tmp_path: Path) -> None:
    """deploy/docker-compose.router.yml: the roles train and evaluate through the router,
    every container exits 0 (the router once its clients have left), `up` returns by itself
    and `down -v` leaves nothing."""
    with compose_project(engine, ROUTER_COMPOSE, tmp_path) as cluster:
        up = cluster.run("up", "--no-build", "--no-color", timeout=600)
        assert up.returncode == 0
        services = {s: cluster.containers(s) for s in ("router", "learner", "actor",
                                                        "evaluator")}
        assert [len(ids) for ids in services.values()] == [1, 1, 2, 1], services
        for service, ids in services.items():
            for cid in ids:
                state = cluster.state(cid)
                assert (state["Running"], state["ExitCode"], state["RestartCount"]) == (
                    False, 0, 0), f"{service} {cid}: {state}"
        assert "every client left" in cluster.logs(services["router"][0])
        learner, evaluator = services["learner"][0], services["evaluator"][0]
        written = logged_checkpoints(cluster.logs(learner))
        report = cluster.read_json(evaluator, f"{RUN_DIR}/eval/report.json")
        assert report is not None, "no report.json in the volume"
        assert [Path(e["checkpoint"]).name for e in report["evaluations"]] == written
        stats = cluster.read_json(learner, f"{RUN_DIR}/learner_stats.json")
        assert stats and len(stats["actors"]) == 2 and stats["transitions_lost"] == 0
        cluster.down()
        assert_removed(cluster)
