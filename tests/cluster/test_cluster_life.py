"""A cluster's life as operators see it: ranks from the learner, an end that reaches every
process, one learner per run directory, and endpoints that are checked."""

from __future__ import annotations

import re
import signal
import time
import urllib.error
import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families
from support.procs import last_json_line
from support.waits import long_run_config, stats_of, unique_namespace, wait_for

from common.protocol import checkpoint as ckpt
from common.runtime import free_port
from evaluator.report import load_evaluations

pytestmark = pytest.mark.slow

EPS = 0.5


def test_ranks_come_from_the_learner_and_the_end_reaches_everyone(processes, tmp_path):
    """Actors 7 and 12, given no cluster size, fly at ε and ε^8 (Ape-X ranks 0 and 1 of 2);
    when the flights are trained, the learner, both actors and the following evaluator all
    end by themselves with exit code 0, every transition accounted for and the last
    checkpoint evaluated; a resumed learner then says the run is finished and exits 0."""
    run_dir, port, ns = tmp_path / "run", free_port(), unique_namespace()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = long_run_config(tmp_path, flights=16, per_actor_eps=True, eps_start=EPS,
                             eps_end=EPS)
    common = ["--preset", "smoke", "--config", str(config), "--namespace", ns]
    # The actors first: they wait for the learner, which then sees both join at once.
    team = [processes.start(f"actor-{i}", "actor", "--id", str(i), "--connect", endpoint,
                            *common) for i in (7, 12)]
    evaluator = processes.start("evaluator", "evaluator", "--follow", "--run-dir",
                                str(run_dir), "--flights", "2", "--workers", "1",
                                "--no-progress", "--connect", endpoint, "--namespace", ns)
    learner = processes.start("learner", "learner", "--run-dir", str(run_dir), "--listen",
                              endpoint, *common)
    for proc in (learner, *team, evaluator):
        wait_for(lambda p=proc: p.poll() is not None, 240, f"{proc.name} to end by itself")
        assert proc.returncode == 0, processes.output(proc, "err")[-2000:]

    flown = {a["actor"]: a for a in (last_json_line(processes.output(p)) for p in team)}
    assert {a: (s["rank"], s["cluster_size"], s["finished"]) for a, s in flown.items()} == {
        7: (0, 2, True), 12: (1, 2, True)}
    stats = stats_of(run_dir)
    assert stats["finished"] and stats["flights"] >= 16
    assert stats["actors"]["7"]["epsilon"] == pytest.approx(EPS)
    assert stats["actors"]["12"]["epsilon"] == pytest.approx(EPS ** 8)
    sent = sum(a["transitions_sent"] for a in flown.values())
    assert stats["transitions_received"] + stats["transitions_lost"] == sent
    last = ckpt.list_checkpoints(run_dir)[-1]
    assert str(last) in {e.checkpoint for e in load_evaluations(run_dir / "eval")}

    began = time.monotonic()
    again = processes.start("learner-again", "learner", "--run-dir", str(run_dir), "--resume",
                            "--listen", f"tcp/127.0.0.1:{free_port()}", *common)
    wait_for(lambda: again.poll() is not None, 60, "the resumed learner to end")
    assert again.returncode == 0
    assert "finished already" in processes.output(again, "err")
    assert time.monotonic() - began < 30
    assert ckpt.list_checkpoints(run_dir)[-1] == last  # nothing rewritten


def test_one_learner_per_run_directory_and_no_stale_lock(processes, tmp_path):
    run_dir = tmp_path / "run"
    common = ["--preset", "smoke", "--config", str(long_run_config(tmp_path)), "--namespace",
              unique_namespace()]

    def learner(name: str):
        return processes.start(name, "learner", "--run-dir", str(run_dir), "--listen",
                               f"tcp/127.0.0.1:{free_port()}", *common)

    first = learner("first")
    wait_for(lambda: stats_of(run_dir), 60, "the first learner's stats")
    second = learner("second")
    wait_for(lambda: second.poll() is not None, 60, "the second learner to give up")
    err = processes.output(second, "err").strip()
    assert second.returncode == 2 and len(err.splitlines()) == 1, err
    assert f"pid {first.pid}" in err and "in use" in err and "Traceback" not in err
    assert first.poll() is None  # the holder is untouched

    assert processes.stop(first, signal.SIGKILL) == -signal.SIGKILL
    third = learner("third")  # the kernel released the dead holder's lock
    wait_for(lambda: "learner up" in processes.output(third, "err"), 60, "the third learner")
    assert processes.stop(third) == 0


@pytest.mark.parametrize("role, flag, endpoint", [
    ("actor", "--connect", "tcp/nohost:abc"),
    ("actor", "--connect", "learner:7447"),
    ("evaluator", "--connect", "tcp/host"),
    ("learner", "--listen", "tcp/0.0.0.0:99999"),
])
def test_a_malformed_endpoint_is_one_line_and_exit_2(processes, tmp_path, role, flag, endpoint):
    extra = {"learner": ["--run-dir", str(tmp_path / "run")],
             "evaluator": ["--follow", "--run-dir", str(tmp_path / "run")]}.get(role, [])
    proc = processes.start(role, role, flag, endpoint, *extra)
    wait_for(lambda: proc.poll() is not None, 60, f"{role} to refuse {endpoint}")
    err = processes.output(proc, "err").strip()
    assert proc.returncode == 2 and len(err.splitlines()) == 1, err
    assert endpoint in err and "Traceback" not in err


def test_an_unreachable_endpoint_is_named_while_the_actor_retries(processes):
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    actor = processes.start("actor", "actor", "--preset", "smoke", "--connect", endpoint,
                            "--namespace", unique_namespace())
    wait_for(lambda: f"no Zenoh peer reached at {endpoint}" in processes.output(actor, "err"),
             60, "a warning naming the endpoint")
    assert actor.poll() is None  # still trying
    assert processes.stop(actor) == 0
    assert last_json_line(processes.output(actor))["env_steps"] == 0


def test_a_learner_killed_with_9_resumes_with_its_replay(processes, tmp_path):
    run_dir, ns = tmp_path / "run", unique_namespace()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--preset", "smoke", "--config",
              str(long_run_config(tmp_path, checkpoint_every=3)), "--namespace", ns]
    learner = processes.start("learner", "learner", "--run-dir", str(run_dir), "--listen",
                              endpoint, *common)
    actor = processes.start("actor", "actor", "--episodes", "9", "--connect", endpoint,
                            *common)
    wait_for(lambda: actor.poll() is not None, 180, "the actor's 9 flights")
    saved = wait_for(lambda: re.search(r"flights-000009\.pt .*replay of (\d+) transitions",
                                       processes.output(learner, "err")), 60,
                     "the checkpoint of flight 9 with its replay")
    assert processes.stop(learner, signal.SIGKILL) == -signal.SIGKILL
    size = int(saved.group(1))
    assert size > 0

    resumed = processes.start("resumed", "learner", "--run-dir", str(run_dir), "--resume",
                              "--listen", endpoint, *common)
    wait_for(lambda: f"replay restored: {size} transitions" in processes.output(resumed, "err"),
             60, "the replay restored")
    assert processes.stop(resumed) == 0


def scrape(port: int, path: str = "/metrics") -> tuple[int, str]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as reply:
            return reply.status, reply.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()
    except urllib.error.URLError:  # not listening (yet)
        return 0, ""


def samples(text: str) -> dict[str, float]:
    """`name{labels}` -> value of a Prometheus text page."""
    return {s.name + ("{" + ",".join(f"{k}={v}" for k, v in sorted(s.labels.items())) + "}"
                      if s.labels else ""): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def test_metrics_agree_with_the_stats_and_health_tells_a_stall(processes, tmp_path):
    run_dir, ns = tmp_path / "run", unique_namespace()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--preset", "smoke", "--config", str(long_run_config(tmp_path)), "--namespace",
              ns]
    learner_port, actor_port = free_port(), free_port()
    learner = processes.start("learner", "learner", "--run-dir", str(run_dir), "--listen",
                              endpoint, "--metrics-port", str(learner_port), *common)
    actor = processes.start("actor", "actor", "--id", "3", "--connect", endpoint,
                            "--metrics-port", str(actor_port), "--health-timeout", "3", *common)
    flying = wait_for(lambda: (m := samples(scrape(actor_port)[1]))
                      and m["quadnav_flights_total"] > 0 and m, 120, "the actor flying")
    assert flying["quadnav_env_steps_total"] > 0 and flying["quadnav_cluster_size"] == 1
    assert flying["quadnav_weights_version"] >= 1
    assert scrape(actor_port, "/health") == (200, "ok\n")
    lagging = wait_for(lambda: (m := samples(scrape(learner_port)[1]))
                       and "quadnav_actor_policy_lag_versions{actor=3}" in m and m, 60,
                       "the actor's policy lag")
    assert lagging["quadnav_actor_policy_lag_versions{actor=3}"] >= 0
    assert lagging["quadnav_replay_ratio_target"] == pytest.approx(1 / 4)  # smoke: 1 per 4

    assert processes.stop(learner, signal.SIGTERM) == 0
    code, reason = wait_for(lambda: (r := scrape(actor_port, "/health"))[0] == 503 and r, 30,
                            "the actor's health to fail without its learner")
    assert "no weights from the learner" in reason
    assert processes.stop(actor) == 0

    # At rest, the metrics of a resumed learner are the stats file's counts.
    again = processes.start("again", "learner", "--run-dir", str(run_dir), "--resume",
                            "--listen", endpoint, "--metrics-port", str(learner_port), *common)
    wait_for(lambda: "learner up" in processes.output(again, "err"), 60, "the resumed learner")
    pairs = {"env_steps": "quadnav_env_steps_total", "updates": "quadnav_updates_total",
             "transitions_received": "quadnav_transitions_received_total",
             "transitions_lost": "quadnav_transitions_lost_total",
             "replay_size": "quadnav_replay_size", "weights_version": "quadnav_weights_version",
             "actors_alive": "quadnav_actors_alive"}

    def agree() -> bool:
        stats, metrics = stats_of(run_dir), samples(scrape(learner_port)[1])
        return stats is not None and stats["pid"] == again.pid and all(
            stats[k] == metrics[m] for k, m in pairs.items())

    wait_for(agree, 30, "the metrics to agree with learner_stats.json")
    assert samples(scrape(learner_port)[1])["quadnav_env_steps_total"] > 0
    assert scrape(learner_port, "/health") == (200, "ok\n")
    assert scrape(learner_port, "/nothing")[0] == 404
    assert processes.stop(again) == 0
