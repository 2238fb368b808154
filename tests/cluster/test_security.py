"""The secured deployment as `python -m deploy.secure` makes it: certificates, passwords, the
learner's access control for N actors and the evaluator, and the compose override. mTLS and
user/password keep strangers out; the access control keeps each process to its own keys."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support.certs import make_secured, passwords, read_config, run_secure, write_config
from support.docker import compose_config
from support.evaluations import evaluated
from support.procs import last_json_line, start_command
from support.waits import long_run_config, stats_of, unique_namespace, wait_for

from common.runtime import free_port
from deploy import secure

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "deploy" / "docker-compose.yml"
SECURED_COMPOSE = ROOT / "deploy" / "docker-compose.secured.yml"
FORGED_VERSION = 10**9


class Cluster:
    """A secured cluster's processes on this machine: its own port, namespace and files."""

    def __init__(self, processes, tmp_path: Path, actors: int,
                 flights: int = 1_000_000) -> None:
        self.processes, self.tmp = processes, tmp_path
        self.ns, self.port = unique_namespace("sec"), free_port()
        self.files = make_secured(tmp_path / "secured", actors, self.ns)
        self.run_dir = tmp_path / "run"
        self.common = ["--preset", "smoke", "--namespace", self.ns,
                       "--config", str(long_run_config(tmp_path, flights=flights))]
        self.connect = f"tls/localhost:{self.port}"  # a name of the learner's certificate

    def config(self, name: str) -> Path:
        return self.files / name / "zenoh.json5"

    def stats(self) -> dict | None:
        return stats_of(self.run_dir)

    def learner(self, wait: bool = True):
        proc = self.processes.start(
            "learner", "learner", "--run-dir", str(self.run_dir), "--listen",
            f"tls/127.0.0.1:{self.port}", "--zenoh-config", str(self.config("learner")),
            *self.common)
        if wait:
            wait_for(lambda: self.stats() or proc.poll() is not None, 120,
                     "the learner's first stats")
            assert proc.poll() is None, self.processes.output(proc, "err")[-2000:]
        return proc

    def evaluator(self):
        """The evaluator, following the run: checkpoints are found by their announcement
        only (the run directory is never polled), so an evaluation shows that announcements
        pass the access control."""
        return self.processes.start(
            "evaluator", "evaluator", "--follow", "--run-dir", str(self.run_dir), "--flights",
            "2", "--workers", "1", "--poll-interval", "3600", "--no-progress", "--namespace",
            self.ns, "--connect", self.connect, "--zenoh-config", str(self.config("evaluator")))

    def actor(self, i: int, config: Path | None = None, name: str | None = None):
        """Actor `i` with its own config (or `config`: a stranger's, a forger's)."""
        return self.processes.start(
            name or f"actor-{i}", "actor", "--id", str(i), "--connect", self.connect,
            "--zenoh-config", str(config or self.config(f"actor-{i}")), *self.common)

    def variant(self, name: str, as_name: str, **tls: str | None) -> Path:
        """`as_name`'s config with some TLS settings changed (None: removed)."""
        config = read_config(self.config(as_name))
        settings = config["transport"]["link"]["tls"]
        for key, value in tls.items():
            if value is None:
                settings.pop(key, None)
            else:
                settings[key] = value
        return write_config(self.tmp / f"{name}.json5", config)

    def stopped_actor(self, proc) -> dict:
        """Stop an actor the way users do; its exit summary."""
        assert self.processes.stop(proc) == 0
        return last_json_line(self.processes.output(proc))


# --- the script ----------------------------------------------------------------------------


def openssl(*argv: str) -> str:
    return subprocess.run(["openssl", *argv], capture_output=True, text=True, check=True,
                          timeout=60).stdout


def test_script_makes_a_cluster_of_n_actors_and_grows_and_shrinks_it(tmp_path):
    out, ns = tmp_path / "secured", "lab-7"
    make_secured(out, 4, ns, hosts=("learner", "learner.example", "10.0.0.1"), extra=())
    names = ["learner", *(f"actor-{i}" for i in range(4)), "evaluator"]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted([*names, "ca"])
    assert (out / ".gitignore").read_text().splitlines()[-1] == "*"
    for name in names:
        d = out / name
        cert = str(d / "cert.pem")
        assert openssl("verify", "-CAfile", str(out / "ca" / "ca.pem"), cert).strip() \
            == f"{cert}: OK"
        text = openssl("x509", "-in", cert, "-noout", "-subject", "-ext",
                       "subjectAltName,extendedKeyUsage", "-nameopt", "RFC2253")
        assert f"subject=CN={name}" in text
        if name == "learner":
            assert "DNS:learner, DNS:learner.example, IP Address:10.0.0.1" in text
            assert "TLS Web Server Authentication" in text
        else:
            assert f"DNS:{name}" in text and "TLS Web Client Authentication" in text
        for secret in ("key.pem", "zenoh.json5"):
            assert stat.S_IMODE((d / secret).stat().st_mode) == 0o600, (name, secret)
        assert (d / "ca.pem").read_bytes() == (out / "ca" / "ca.pem").read_bytes()
        config = read_config(d / "zenoh.json5")
        tls = config["transport"]["link"]["tls"]
        assert all(v.startswith(f"/etc/quadnav/{name}/") for k, v in tls.items()
                   if k != "enable_mtls"), tls
        if name != "learner":
            assert config["mode"] == "client"
            assert config["connect"]["endpoints"] == ["tls/learner:7447"]
            assert config["transport"]["auth"]["usrpwd"] == {
                "user": name, "password": passwords(out)[name]}
    users = passwords(out)
    assert sorted(users) == sorted(names[1:]) and len(set(users.values())) == 5
    assert stat.S_IMODE((out / "learner" / "users.txt").stat().st_mode) == 0o600

    # the learner's access control, as Zenoh reads it: exactly actors 0..3 and the evaluator
    import zenoh

    acl = json.loads(zenoh.Config.from_file(str(out / "learner" / "zenoh.json5"))
                     .get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    policies = {p["id"]: p for p in acl["policies"]}
    assert set(policies) == set(names[1:])
    assert {s["id"]: (s["cert_common_names"], s["usernames"]) for s in acl["subjects"]} \
        == {n: ([n], [n]) for n in names[1:]}

    def allowed(policy: str, flow: str) -> set[tuple[str, str]]:
        """(message, key) pairs the policy allows in `flow`."""
        return {(m, k) for r in policies[policy]["rules"] if flow in rules[r]["flows"]
                for m in rules[r]["messages"] for k in rules[r]["key_exprs"]}

    for i in range(4):
        assert allowed(f"actor-{i}", "ingress") == {
            ("put", f"{ns}/transitions/{i}"), ("put", f"{ns}/episodes/{i}"),
            ("liveliness_token", f"{ns}/alive/actor/{i}"),
            ("declare_subscriber", f"{ns}/weights"), ("declare_subscriber", f"{ns}/finished"),
            ("query", f"{ns}/weights/latest")}
    assert allowed("evaluator", "ingress") == {
        ("put", f"{ns}/eval_reports"), ("liveliness_token", f"{ns}/alive/evaluator"),
        ("declare_subscriber", f"{ns}/checkpoints"),
        ("declare_subscriber", f"{ns}/finished")}
    for policy in policies:  # the learner's own messages (weights, finished...) go out
        assert ("put", f"{ns}/**") in allowed(policy, "egress")
        assert ("reply", f"{ns}/**") in allowed(policy, "egress")

    # grow to 5: what was made is kept, actor-4 is added; shrink to 2: actors 2..4 are gone
    before = {n: ((out / n / "cert.pem").read_bytes(), users[n]) for n in names[1:]}
    ca = (out / "ca" / "ca.key").read_bytes()
    done = run_secure("--actors", "5", "--out", str(out), "--namespace", ns, "--hosts",
                      "learner,learner.example,10.0.0.1")
    assert done.returncode == 0, done.stderr
    assert (out / "ca" / "ca.key").read_bytes() == ca
    grown = passwords(out)
    assert sorted(grown) == sorted([*names[1:], "actor-4"])
    for n, (cert, password) in before.items():
        assert (out / n / "cert.pem").read_bytes() == cert and grown[n] == password, n
    grown_acl = read_config(out / "learner" / "zenoh.json5")["access_control"]
    assert [s["id"] for s in grown_acl["subjects"]] == [*(f"actor-{i}" for i in range(5)),
                                                        "evaluator"]
    done = run_secure("--actors", "2", "--out", str(out), "--namespace", ns)
    assert done.returncode == 0, done.stderr
    assert "removed (no longer in the cluster): actor-2, actor-3, actor-4" in done.stdout
    assert sorted(passwords(out)) == ["actor-0", "actor-1", "evaluator"]
    assert not any((out / f"actor-{i}").exists() for i in (2, 3, 4))
    shrunk = read_config(out / "learner" / "zenoh.json5")["access_control"]
    assert [s["id"] for s in shrunk["subjects"]] == ["actor-0", "actor-1", "evaluator"]
    assert not any("actor-2" in r["id"] for r in shrunk["rules"])


@pytest.mark.parametrize("args, message", [
    (["--actors", "0"], "--actors must be at least 1, got 0"),
    (["--actors", "two"], "not a whole number: 'two'"),
    (["--actors", "2", "--namespace", "a/*"], "invalid namespace 'a/*'"),
    (["--actors", "2", "--hosts", "learner,bad_host!"], "'bad_host!' is neither"),
    (["--actors", "2", "--hosts", ","], "--hosts needs at least one"),
    (["--actors", "2", "--port", "70000"], "--port must be in 1..65535"),
    (["--actors", "2", "--install-dir", "etc/quadnav"], "must be an absolute path"),
    (["--actors", "2", "--in-place", "--install-dir", "/x"], "not allowed with argument"),
    ([], "the following arguments are required: --actors"),
])
def test_script_rejects_bad_input_in_one_line(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exit_:
        secure.main([*args, "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("python -m deploy.secure: error: ") and message in err, err
    assert err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_script_keeps_out_of_a_directory_it_did_not_make(tmp_path, capsys):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    assert secure.main(["--actors", "1", "--out", str(tmp_path / "mine")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds no earlier output of this script" in err, err
    assert os.listdir(tmp_path / "mine") == ["notes.txt"]


def test_script_help_explains():
    done = subprocess.run([sys.executable, "-m", "deploy.secure", "--help"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0
    for words in ("--actors N", "--out DIR", "--namespace", "--hosts", "--in-place",
                  "ca.key", "users.txt", "docker-compose.secured.yml", "access control"):
        assert words in done.stdout, words


# --- the secured cluster at work -----------------------------------------------------------


def eval_curves(run_dir: Path) -> set[str]:
    """The learner's TensorBoard scalar tags under eval/ (what it made of eval reports)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tensorboard"))
    acc.Reload()
    return {t for t in acc.Tags().get("scalars", []) if t.startswith("eval/")}


@pytest.mark.slow
def test_secured_cluster_of_three_actors_trains_and_is_evaluated(processes, tmp_path):
    pytest.importorskip("tensorboard", reason="the learner shows eval reports as curves")
    c = Cluster(processes, tmp_path, actors=3)
    learner = c.learner()
    evaluator = c.evaluator()
    wait_for(lambda: "following" in processes.output(evaluator, "err"), 120,
             "the evaluator to reach the learner")
    actors = [c.actor(i) for i in range(3)]
    s = wait_for(lambda: (s := c.stats()) and s["actors_alive_ids"] == [0, 1, 2]
                 and all(s["actors"].get(str(i), {}).get("received", 0) > 100
                         and s["actors"][str(i)]["weights_version"] >= 1 for i in range(3))
                 and s, 240, "all three actors to train over mTLS")
    assert s["messages_rejected"] == 0
    wait_for(lambda: evaluated(c.run_dir / "eval"), 240, "an evaluation of an announced "
             "checkpoint")
    wait_for(lambda: "eval/collision_rate" in eval_curves(c.run_dir), 60,
             "the evaluator's report at the learner", period=1.0)
    sent = {i: c.stopped_actor(proc)["transitions_sent"] for i, proc in enumerate(actors)}
    final = wait_for(lambda: (s := c.stats()) and all(
        s["actors"][str(i)]["received"] == sent[i] for i in range(3)) and s, 30,
        "every actor's transitions, and no more")
    for i in range(3):
        track = final["actors"][str(i)]
        assert track["lost"] == 0 and track["dropped"] == 0, (i, track)
    assert final["messages_rejected"] == 0
    assert processes.stop(evaluator) == 0
    assert processes.stop(learner) == 0


@pytest.mark.slow
def test_the_end_of_the_run_reaches_the_actors_and_the_evaluator(processes, tmp_path):
    """`NS/finished` passes the access control: a finished run stops every process."""
    c = Cluster(processes, tmp_path, actors=2, flights=6)
    # The others first: clients retry until the learner is up, so that all are there when the
    # (short) run begins.
    others = [c.actor(0), c.actor(1), c.evaluator()]
    for proc in others:
        wait_for(lambda proc=proc: "no Zenoh router reachable yet" in processes.output(
            proc, "err"), 120, f"{proc.name} to wait for the learner")
    learner = c.learner(wait=False)
    for proc in [learner, *others]:  # nobody is stopped: the end of the run ends them all
        wait_for(lambda proc=proc: proc.poll() is not None, 240, f"{proc.name} to end")
        assert proc.returncode == 0, (proc.name, processes.output(proc, "err")[-2000:])
    stats = c.stats()
    assert stats["finished"] and stats["flights"] >= 6, stats
    for i in range(2):
        summary = last_json_line(processes.output(others[i]))
        assert summary["finished"] is True, summary
        assert stats["actors"][str(i)]["received"] == summary["transitions_sent"] > 0
    assert "every checkpoint is evaluated" in processes.output(others[2], "err")
    assert evaluated(c.run_dir / "eval")


@pytest.mark.slow
def test_strangers_are_kept_out(processes, tmp_path):
    c = Cluster(processes, tmp_path, actors=2)
    other = make_secured(tmp_path / "other", 2, c.ns)  # another CA, the same names
    ca = str(c.files / "actor-1" / "ca.pem")
    strangers = {
        # no certificate at all, the right password
        "no-cert": c.variant("no-cert", "actor-1", connect_private_key=None,
                             connect_certificate=None),
        # a certificate for actor-1 from another CA, the right password
        "other-ca": c.variant("other-ca", "actor-1",
                              connect_private_key=str(other / "actor-1" / "key.pem"),
                              connect_certificate=str(other / "actor-1" / "cert.pem"),
                              root_ca_certificate=ca),
    }
    config = read_config(c.config("actor-1"))
    config["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    strangers["bad-password"] = write_config(tmp_path / "bad-password.json5", config)
    # actor 1's certificate with actor 0's user name and password: it gets in, but is nobody
    config["transport"]["auth"]["usrpwd"] = {"user": "actor-0",
                                             "password": passwords(c.files)["actor-0"]}
    mismatch = write_config(tmp_path / "mismatch.json5", config)
    learner = c.learner()
    actor0 = c.actor(0)
    outside = {name: c.actor(1, cfg, name) for name, cfg in strangers.items()}
    nobody = c.actor(1, mismatch, "mismatch")
    wait_for(lambda: "waiting for the learner's weights" in processes.output(nobody, "err"),
             120, "the mismatched identity to connect and wait for weights")
    wait_for(lambda: (s := c.stats()) and s["weights_version"] > 3
             and s["actors"].get("0", {}).get("received", 0) > 200, 180,
             "actor 0 to train over mTLS")
    s = c.stats()
    assert set(s["actors"]) == {"0"} and s["actors_alive_ids"] == [0], s["actors"]
    assert s["messages_rejected"] == 0
    for name, proc in outside.items():  # still outside, retrying; they stop when told
        assert proc.poll() is None, name
        assert processes.stop(proc) == 0, name
        assert "stopped before a Zenoh router was reached" in processes.output(proc, "err"), name
        assert "transitions_sent" not in processes.output(proc), name
    summary = c.stopped_actor(nobody)  # connected, but allowed nothing: no weights, no token
    assert summary["weights_version"] == -1 and summary["transitions_sent"] == 0, summary
    # The real actor 1 gets in with its own files.
    actor1 = c.actor(1)
    wait_for(lambda: (s := c.stats()) and s["actors_alive_ids"] == [0, 1]
             and s["actors"].get("1", {}).get("received", 0) > 0, 120,
             "the real actor 1 to join and train")
    for proc in (actor0, actor1):
        assert c.stopped_actor(proc)["transitions_sent"] > 0
    assert processes.stop(learner) == 0


FORGER = r'''
import json, sys, time
import numpy as np
from common.protocol import routes, wire
from common.network import QNetwork, named_arrays
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

config_file, endpoint, ns, release = sys.argv[1:5]
own, others = int(sys.argv[5]), [int(a) for a in sys.argv[6:]]  # own: -1 for the evaluator
weights = wire.encode(wire.Weights(version=10**9, tensors=named_arrays(QNetwork()),
                                   env_steps=10**12, epsilon=1.0))

def batch(actor):
    return wire.encode(wire.TransitionBatch(
        actor=actor, seq=10**9, episode=10**6, first_frame=np.zeros((80, 80), np.uint8),
        frames=np.zeros((1, 80, 80), np.uint8), actions=np.zeros(1, np.uint8),
        rewards=np.zeros(1, np.float32), terminated=np.ones(1, bool),
        truncated=np.zeros(1, bool)))

episode = wire.encode(wire.EpisodeSummary(
    actor=others[0], episode=10**6, steps=1, episode_return=1e6, collided=False,
    reached_goal=True, truncated=False, transitions_sent=1, weights_version=10**9,
    epsilon=1.0, steps_per_s=1.0))
forged = {batch(a) for a in range(10)}
snooped = []
with ZenohTransport.open(make_zenoh_config(config_file=config_file, connect=[endpoint]),
                         timeout=60) as t:
    # (our own forged batches come back to us locally: only the others' count)
    t.subscribe(routes.TRANSITIONS.pattern(ns), lambda k, p: p not in forged and snooped.append(k))
    t.subscribe(routes.EPISODES.pattern(ns), lambda k, p: p != episode and snooped.append(k))
    t.subscribe(routes.EVAL_REPORTS.key(ns), lambda k, p: snooped.append(k))
    tokens = [routes.ALIVE_ACTOR.declare(t, ns, a) for a in others]
    weights_readable = t.query(routes.WEIGHTS_LATEST.key(ns), timeout=3) is not None
    for _ in range(20):
        t.publish(routes.WEIGHTS.key(ns), weights)
        for a in others:  # as another actor, on its keys
            t.publish(routes.TRANSITIONS.key(ns, a), batch(a))
            t.publish(routes.EPISODES.key(ns, a), episode)
        if own >= 0:  # on our own key, a batch that names another actor
            t.publish(routes.TRANSITIONS.key(ns, own), batch(others[0]))
        time.sleep(0.1)
    print("published", flush=True)
    deadline = time.monotonic() + 120
    while not __import__("os").path.exists(release) and time.monotonic() < deadline:
        time.sleep(0.1)  # hold the forged tokens while the test looks at the learner
    for token in tokens:
        token.close()
print(json.dumps({"published": 20, "snooped": len(snooped),
                  "weights_readable": weights_readable}), flush=True)
'''


@pytest.mark.slow
def test_forgers_are_refused(processes, tmp_path):
    """Actor 1's credentials publishing as actors 0 and 2 (whose ids the cluster has), and
    the evaluator's publishing weights and transitions, change nothing at the learner or at
    the actors; neither can listen to the actors' transitions."""
    c = Cluster(processes, tmp_path, actors=3)
    learner = c.learner()
    actors = [c.actor(i) for i in range(2)]  # actor 2 is in the cluster but not running
    before = wait_for(lambda: (s := c.stats()) and s["actors_alive_ids"] == [0, 1]
                      and all(s["actors"].get(str(i), {}).get("weights_version", -1) >= 1
                              for i in range(2)) and s, 180,
                      "actors 0 and 1 to fly the learner's weights")
    script = tmp_path / "forger.py"
    script.write_text(FORGER)
    release = tmp_path / "release"
    forgers = {
        "forger-actor-1": start_command(processes, "forger-actor-1", [
            sys.executable, str(script), str(c.config("actor-1")), c.connect, c.ns,
            str(release), "1", "2", "0"], env={"PYTHONPATH": str(ROOT)}),
        "forger-evaluator": start_command(processes, "forger-evaluator", [
            sys.executable, str(script), str(c.config("evaluator")), c.connect, c.ns,
            str(release), "-1", "2"], env={"PYTHONPATH": str(ROOT)}),
    }
    for name, proc in forgers.items():
        wait_for(lambda proc=proc: "published" in processes.output(proc)
                 or proc.poll() is not None, 120, f"{name} to publish")
        assert proc.poll() is None, processes.output(proc, "err")[-2000:]
    published_at = time.time()
    # While the forged tokens are held: the learner has no actor 2, and the batch that
    # actor 1 put on its own key naming actor 0 was rejected by the learner's own check
    # (the access control cannot look inside a payload), each of the 20.
    s = wait_for(lambda: (s := c.stats()) and s["time"] > published_at + 2
                 and s["messages_rejected"] >= 20 and s, 60,
                 "the learner's stats after the forgeries")
    assert s["actors_alive_ids"] == [0, 1] and set(s["actors"]) == {"0", "1"}, s["actors"]
    assert s["messages_rejected"] == 20, s
    release.write_text("")
    reports = {}
    for name, proc in forgers.items():
        proc.wait(60)
        assert proc.returncode == 0, processes.output(proc, "err")[-2000:]
        reports[name] = json.loads(processes.output(proc).strip().splitlines()[-1])
    assert reports["forger-actor-1"] == {"published": 20, "snooped": 0,
                                         "weights_readable": True}
    assert reports["forger-evaluator"] == {"published": 20, "snooped": 0,
                                           "weights_readable": False}
    after = wait_for(lambda: (s := c.stats()) and all(
        s["actors"][str(i)]["weights_version"] > before["weights_version"] for i in range(2))
        and s, 120, "both actors to fly newer weights of the learner")
    assert after["messages_rejected"] == 20
    for i in range(2):
        track = after["actors"][str(i)]
        assert track["lost"] == 0 and track["dropped"] == 0, track  # no forged seq got in
    assert max(t["weights_version"] for t in after["actors"].values()) \
        <= after["weights_version"] < FORGED_VERSION
    sent = {}
    for i, proc in enumerate(actors):
        summary = c.stopped_actor(proc)
        assert summary["weights_version"] < FORGED_VERSION
        sent[i] = summary["transitions_sent"]
    final = wait_for(lambda: (s := c.stats()) and all(
        s["actors"][str(i)]["received"] == sent[i] for i in range(2)) and s, 30,
        "the actors' own transitions, and no more")
    assert set(final["actors"]) == {"0", "1"} and final["actors"]["0"]["lost"] == 0
    assert processes.stop(learner) == 0


# --- docker-compose ------------------------------------------------------------------------


def check_secured_services(config: dict, actors: int, ns: str, sources: dict[str, Path]):
    services = config["services"]
    assert set(services) == {"learner", "actor", "evaluator",
                             *(f"actor-{i}" for i in range(actors))}
    assert services["actor"]["profiles"] == ["unsecured"]  # the replicas stay off

    def mounted(name: str) -> str:
        binds = [v for v in services[name]["volumes"] if isinstance(v, dict)
                 and v.get("type") == "bind"]
        assert len(binds) == 1 and binds[0]["read_only"] is True, binds
        assert Path(binds[0]["source"]) == sources[name].resolve(), binds
        return binds[0]["target"]

    for name in ["learner", "evaluator", *(f"actor-{i}" for i in range(actors))]:
        service, target = services[name], mounted(name)
        command = service["command"]
        assert command[command.index("--zenoh-config") + 1] == f"{target}/zenoh.json5"
        assert command[command.index("--namespace") + 1] == ns
        assert any(str(v).startswith("runs:/runs") or (isinstance(v, dict)
                   and v.get("target") == "/runs") for v in service["volumes"]), name
        if name != "learner":
            assert command[command.index("--connect") + 1] == "tls/learner:7447"
    for i in range(actors):
        service = services[f"actor-{i}"]
        assert service["command"][:3] == ["actor", "--id", str(i)]
        assert "--num-actors" not in service["command"]
        assert service["build"]["dockerfile"] == "deploy/Dockerfile"
        assert "learner" in service["depends_on"]
    assert services["learner"]["command"][0] == "learner"
    assert services["evaluator"]["command"][:2] == ["evaluator", "--follow"]


def test_generated_compose_override_validates(tmp_path):
    out = make_secured(tmp_path / "secured", 3, "lab", hosts=("learner",), extra=())
    override = out / "docker-compose.secured.yml"
    config = compose_config(COMPOSE, override, env={"QUADNAV_PRESET": "smoke"})
    check_secured_services(config, 3, "lab", {n: out / n for n in
                                              ["learner", "evaluator", "actor-0", "actor-1",
                                               "actor-2"]})
    command = config["services"]["actor-2"]["command"]
    assert command[command.index("--preset") + 1] == "smoke"
    assert config["services"]["learner"]["volumes"]  # the runs volume is still there


def test_shipped_compose_override_is_the_scripts_and_validates():
    """deploy/docker-compose.secured.yml is what `python -m deploy.secure --actors 2 --out
    secured --compose deploy/docker-compose.secured.yml` writes (run from the repository
    root: the files in ROOT/secured, mounted at /etc/quadnav/NAME)."""
    names = ["learner", "actor-0", "actor-1", "evaluator"]
    mounts = {n: (secure.compose_source(ROOT / "secured" / n), f"/etc/quadnav/{n}")
              for n in names}
    assert mounts["actor-0"][0] == "../secured/actor-0"
    assert SECURED_COMPOSE.read_text() == secure.compose_override(2, "quadnav", mounts)
    config = compose_config(COMPOSE, SECURED_COMPOSE)
    check_secured_services(config, 2, "quadnav", {n: ROOT / "secured" / n for n in names})
