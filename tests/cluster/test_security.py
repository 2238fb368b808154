"""The secured deployment: deploy/zenoh/secured-*.json5 as shipped, with
certificates made by openssl at test time. mTLS and user/password keep strangers out; the
learner's access control keeps each actor to its own keys and the weights."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from support.certs import make_certificates
from support.procs import last_json_line, start_command
from support.waits import long_run_config, read_json, unique_namespace, wait_for

from common.runtime import free_port

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
ZENOH = ROOT / "deploy" / "zenoh"
PASSWORDS = {"actor-0": "pw-actor-0", "actor-1": "pw-actor-1", "evaluator": "pw-eval"}
FORGED_VERSION = 10**9


def secured_config(out: Path, template: str, ns: str, certs: Path, users: Path,
                   identity: str | None = None, password: str | None = None) -> Path:
    """One of the shipped secured configs with this test's paths, namespace and identity."""
    text = (ZENOH / template).read_text()
    text = text.replace("/etc/quadnav/certs/", f"{certs}/")
    text = text.replace("/etc/quadnav/users.txt", str(users))
    text = text.replace('"quadnav/', f'"{ns}/')
    if identity is not None:
        text = text.replace("/actor.key", f"/{identity}.key")
        text = text.replace("/actor.pem", f"/{identity}.pem")
        text = text.replace('user: "actor-0"', f'user: "{identity}"')
        text = text.replace('password: "change-me-actor-0"', f'password: "{password}"')
    out.write_text(text)
    return out


FORGER = r'''
import json, sys, time
import numpy as np
from common.protocol import routes, wire
from common.network import QNetwork, named_arrays
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

config_file, endpoint, ns = sys.argv[1:4]
weights = wire.encode(wire.Weights(version=10**9, tensors=named_arrays(QNetwork()),
                                   env_steps=10**12, epsilon=1.0))
batch = wire.encode(wire.TransitionBatch(
    actor=0, seq=10**9, episode=10**6, first_frame=np.zeros((80, 80), np.uint8),
    frames=np.zeros((1, 80, 80), np.uint8), actions=np.zeros(1, np.uint8),
    rewards=np.zeros(1, np.float32), terminated=np.ones(1, bool), truncated=np.zeros(1, bool)))
snooped = []
with ZenohTransport.open(make_zenoh_config(config_file=config_file, connect=[endpoint]),
                         timeout=60) as t:
    # (our own forged batches come back to us locally: only the others' count)
    t.subscribe(routes.TRANSITIONS.pattern(ns), lambda k, p: p != batch and snooped.append(k))
    t.subscribe(routes.EPISODES.pattern(ns), lambda k, p: snooped.append(k))
    for _ in range(20):  # the attack: actor 1 publishes weights and actor 0's transitions
        t.publish(routes.WEIGHTS.key(ns), weights)
        t.publish(routes.TRANSITIONS.key(ns, 0), batch)
        time.sleep(0.1)
    time.sleep(2)  # listen a little longer for anything routed to us
print(json.dumps({"published": 20, "snooped": len(snooped)}), flush=True)
'''


def test_secured_cluster_keeps_strangers_and_forgers_out(processes, tmp_path):
    ns, port = unique_namespace(), free_port()
    certs = make_certificates(tmp_path / "certs", ["learner", "actor-0", "actor-1"])
    rogue = make_certificates(tmp_path / "rogue", ["actor-1"])  # another CA, same CN
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    learner_cfg = secured_config(tmp_path / "learner.json5", "secured-learner.json5", ns,
                                 certs, users)
    actor_cfg = {i: secured_config(tmp_path / f"actor-{i}.json5", "secured-actor.json5", ns,
                                   certs, users, f"actor-{i}", PASSWORDS[f"actor-{i}"])
                 for i in range(2)}
    bad_cert_cfg = secured_config(tmp_path / "bad-cert.json5", "secured-actor.json5", ns,
                                  rogue, users, "actor-1", PASSWORDS["actor-1"])
    bad_cert_cfg.write_text(bad_cert_cfg.read_text().replace(f"{rogue}/ca.pem",
                                                             f"{certs}/ca.pem"))
    bad_password_cfg = secured_config(tmp_path / "bad-password.json5", "secured-actor.json5",
                                      ns, certs, users, "actor-1", "not-the-password")
    run_dir = tmp_path / "run"
    common = ["--preset", "smoke", "--config", str(long_run_config(tmp_path)),
              "--namespace", ns]
    server, connect = f"tls/127.0.0.1:{port}", f"tls/localhost:{port}"

    def stats():
        return read_json(run_dir / "learner_stats.json")

    learner = processes.start("learner", "learner", "--run-dir", str(run_dir), "--listen",
                              server, "--zenoh-config", str(learner_cfg), *common)

    def start_actor(name, i, cfg):
        return processes.start(name, "actor", "--id", str(i), "--num-actors", "2",
                               "--connect", connect, "--zenoh-config", str(cfg), *common)

    actor0 = start_actor("actor-0", 0, actor_cfg[0])
    # Two strangers try to join as actor 1: a certificate from another CA (right password),
    # and the right certificate with a wrong password.
    strangers = [start_actor("bad-cert", 1, bad_cert_cfg),
                 start_actor("bad-password", 1, bad_password_cfg)]
    wait_for(lambda: (s := stats()) and s["weights_version"] > 3
             and s["actors"].get("0", {}).get("received", 0) > 200, 120,
             "actor 0 to train over mTLS")
    s = stats()
    assert set(s["actors"]) == {"0"} and s["actors_alive_ids"] == [0], s["actors"]
    assert s["messages_rejected"] == 0
    for proc in strangers:  # still outside, retrying; they stop when told, never got in
        assert proc.poll() is None
        assert processes.stop(proc) == 0
        assert "stopped before a Zenoh router was reached" in processes.output(proc, "err")
        assert "transitions_sent" not in processes.output(proc)
    # The real actor 1 gets in with the same file but its own certificate and password.
    actor1 = start_actor("actor-1", 1, actor_cfg[1])
    before = wait_for(lambda: (s := stats()) and s["actors_alive_ids"] == [0, 1]
                      and s["actors"].get("1", {}).get("weights_version", -1) >= 1 and s, 90,
                      "the real actor 1 to join and fly the learner's weights")
    # Actor 1 (its own valid credentials) forges weights and actor 0's transitions, and tries
    # to listen to the other actors' transitions.
    forger_script = tmp_path / "forger.py"
    forger_script.write_text(FORGER)
    forger = start_command(processes, "forger", [sys.executable, str(forger_script),
                                                 str(actor_cfg[1]), connect, ns])
    forger.wait(90)
    assert forger.returncode == 0, processes.output(forger, "err")[-2000:]
    report = json.loads(processes.output(forger).strip().splitlines()[-1])
    assert report == {"published": 20, "snooped": 0}
    after = wait_for(lambda: (s := stats()) and all(
        s["actors"][str(i)]["weights_version"] > before["weights_version"] for i in range(2))
        and s, 90, "both actors to fly newer weights of the learner")
    assert after["messages_rejected"] == 0
    track = after["actors"]["0"]
    assert track["lost"] == 0 and track["dropped"] == 0, track  # no forged seq got in
    assert max(t["weights_version"] for t in after["actors"].values()) \
        <= after["weights_version"] < FORGED_VERSION
    sent = {}
    for i, proc in enumerate((actor0, actor1)):
        assert processes.stop(proc) == 0
        summary = last_json_line(processes.output(proc))
        assert summary["weights_version"] < FORGED_VERSION
        sent[i] = summary["transitions_sent"]
    final = wait_for(lambda: (s := stats()) and s["actors"]["0"]["received"] == sent[0]
                     and s, 30, "actor 0's own transitions, and no more")
    assert final["actors"]["0"]["lost"] == 0
    assert processes.stop(learner) == 0
