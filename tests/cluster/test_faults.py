"""What users will try: kill -9 an actor or the learner, feed every topic garbage. Real processes
over real Zenoh on loopback; everything is stopped at teardown."""

from __future__ import annotations

import os
import random
import signal
import time

import pytest
import zenoh
from support.procs import last_json_line
from support.waits import long_run_config, stats_of, unique_namespace, wait_for
from support.weights import join_weights, split_weights

from common.protocol import checkpoint as ckpt
from common.runtime import free_port

pytestmark = pytest.mark.slow

PACE = 250  # fuzzed messages in flight to the learner at most


class Cluster:
    """A learner and actors on loopback, smoke preset, training until stopped."""

    def __init__(self, processes, tmp_path, actors=2, **config):
        self.processes, self.run_dir = processes, tmp_path / "run"
        self.ns, self.port = unique_namespace(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.common = ["--preset", "smoke", "--config",
                       str(long_run_config(tmp_path, **config)), "--namespace", self.ns]
        self.learner = self.start_learner()
        self.actors = {i: self.start_actor(i) for i in range(actors)}
        self.restarts = 0

    def start_learner(self, resume=False):
        name = f"learner-{self.restarts}" if resume else "learner"
        return self.processes.start(name, "learner", "--run-dir", str(self.run_dir),
                                    "--listen", self.endpoint, *(["--resume"] * resume),
                                    *self.common)

    def restart_learner(self):
        self.restarts += 1
        self.learner = self.start_learner(resume=True)
        return self.learner

    def start_actor(self, i, name=None, extra=()):
        return self.processes.start(name or f"actor-{i}", "actor", "--id", str(i),
                                    "--connect", self.endpoint,
                                    *extra, *self.common)

    def stats(self):
        return stats_of(self.run_dir)

    def stats_of_current_learner(self):
        s = self.stats()
        return s if s and s["pid"] == self.learner.pid else None


def kill9(proc):
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)


def _templates() -> dict[str, bytes]:
    """One valid message of each kind a learner or an actor reads."""
    import numpy as np

    from common.network import QNetwork, named_arrays
    from common.protocol import wire

    batch = wire.TransitionBatch(
        actor=0, seq=0, episode=0, first_frame=np.zeros((80, 80), np.uint8),
        frames=np.full((3, 80, 80), 7, np.uint8), actions=np.array([1, 2, 12], np.uint8),
        rewards=np.array([0.5, -0.25, 1.0], np.float32), terminated=np.zeros(3, bool),
        truncated=np.array([False, False, True]))
    episode = wire.EpisodeSummary(actor=0, episode=0, steps=3, episode_return=1.25,
                                  collided=False, reached_goal=False, truncated=True,
                                  transitions_sent=3, weights_version=1, epsilon=0.1,
                                  steps_per_s=20.0)
    report = wire.EvalReport(checkpoint="runs/x/flights-000100.pt", flights_trained=100,
                             metrics={"collision_rate": 0.5, "success_rate": 0.25})
    weights = wire.Weights(version=10**6, tensors=named_arrays(QNetwork()), env_steps=10**9,
                           epsilon=0.05)
    return {"transitions": wire.encode(batch), "episode": wire.encode(episode),
            "eval_report": wire.encode(report), "weights": wire.encode(weights)}


def _bad_messages(st, templates: dict[str, bytes]):
    """A hypothesis strategy of (template kind, payload): garbage, truncated, mutated, wrong
    version or kind, NaN-carrying and oversized variants of the valid templates."""
    import math
    import struct

    import msgpack

    from common.protocol import wire

    ints = st.integers(-2**63, 2**64 - 1)  # what msgpack can carry
    weird = st.one_of(
        st.none(), st.booleans(), ints, st.floats(allow_nan=True),
        st.sampled_from([math.nan, math.inf, -math.inf]), st.text(max_size=20),
        st.binary(max_size=64), st.lists(ints, max_size=3),
        st.dictionaries(st.text(max_size=5), ints, max_size=3))
    any_msgpack = st.recursive(
        st.one_of(st.none(), st.booleans(), ints,
                  st.floats(allow_nan=True), st.text(max_size=30), st.binary(max_size=200)),
        lambda inner: st.one_of(st.lists(inner, max_size=5),
                                st.dictionaries(st.text(max_size=10), inner, max_size=5)),
        max_leaves=20)

    def as_map(kind):
        return msgpack.unpackb(templates[kind], raw=False)

    def pack(m):
        return msgpack.packb(m, use_bin_type=True)

    @st.composite
    def mutated(draw, kind):
        m = as_map(kind)
        how = draw(st.sampled_from(["truncate", "flip", "field", "drop", "extra", "version",
                                    "kind", "nan", "oversized", "other_kind"]))
        raw = templates[kind]
        if how == "truncate":
            return raw[:draw(st.integers(0, len(raw) - 1))]
        if how == "flip":
            i = draw(st.integers(0, len(raw) - 1))
            return raw[:i] + bytes([draw(st.integers(0, 255))]) + raw[i + 1:]
        fields = sorted(k for k in m if k not in ("v", "kind"))
        if how == "field":
            m[draw(st.sampled_from(fields))] = draw(weird)
        elif how == "drop":
            del m[draw(st.sampled_from([*fields, "v", "kind"]))]
        elif how == "extra":
            m[draw(st.text(min_size=1, max_size=10).filter(lambda k: k not in m))] = 0
        elif how == "version":
            m["v"] = draw(st.one_of(
                st.integers(-5, 1000).filter(lambda v: v != wire.SCHEMA_VERSIONS[kind]), weird))
        elif how == "kind":
            m["kind"] = draw(st.one_of(st.sampled_from(sorted(wire.MAX_BYTES)), weird))
        elif how == "nan":
            bad = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
            if kind == "transitions":
                m["rewards"] = struct.pack("<3f", 0.0, bad, 1.0)
            elif kind == "episode":
                m[draw(st.sampled_from(["episode_return", "epsilon", "steps_per_s"]))] = bad
            else:
                m["metrics"]["collision_rate"] = bad
        elif how == "oversized":
            return raw + b"\0" * (wire.MAX_BYTES[kind] + 1 - len(raw))
        elif how == "other_kind":
            other = draw(st.sampled_from(sorted(k for k in templates if k != kind)))
            return templates[other]
        return pack(m)

    return st.one_of(st.binary(max_size=4096), any_msgpack.map(pack), mutated("transitions"),
                     mutated("episode"), mutated("eval_report"))


def _mutated_weights(st, templates):
    """Broken weights: the same mutations as `_bad_messages`, on the (3 MB) weights message."""
    import math
    import struct

    from common.protocol import wire

    raw = templates["weights"]
    base, base_data = split_weights(raw)

    @st.composite
    def mutated(draw):
        how = draw(st.sampled_from(["truncate", "flip", "field", "drop", "version", "kind",
                                    "nan", "shape", "oversized", "other_kind", "garbage"]))
        if how == "truncate":
            return raw[:draw(st.integers(0, len(raw) - 1))]
        if how == "flip":
            i = draw(st.integers(0, len(raw) - 1))
            return raw[:i] + bytes([draw(st.integers(0, 255))]) + raw[i + 1:]
        if how == "oversized":
            return raw + b"\0" * (wire.MAX_BYTES["weights"] + 1 - len(raw))
        if how == "other_kind":
            return templates[draw(st.sampled_from(["transitions", "episode", "eval_report"]))]
        if how == "garbage":
            return draw(st.binary(max_size=4096))
        m = {**base, "tensors": [dict(t) for t in base["tensors"]]}
        data = list(base_data)
        if how == "field":
            m[draw(st.sampled_from(["version", "env_steps", "epsilon", "env_steps_allowed",
                                        "tensors", "checksum"]))] \
                = draw(st.one_of(st.none(), st.integers(-2**63, -1), st.floats(allow_nan=True),
                                 st.text(max_size=5), st.binary(max_size=16)))
        elif how == "drop":
            del m[draw(st.sampled_from(sorted(m)))]
        elif how == "version":
            m["v"] = draw(st.integers(-5, 1000).filter(
                lambda v: v != wire.SCHEMA_VERSIONS["weights"]))
        elif how == "kind":
            m["kind"] = draw(st.sampled_from(["transitions", "episode", "", "Weights"]))
        else:
            i = draw(st.integers(0, len(m["tensors"]) - 1))
            if how == "nan":
                bad = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
                data[i] = struct.pack("<f", bad) + data[i][4:]
            else:  # a consistent tensor of the wrong shape for the actors' network
                m["tensors"][i]["shape"], data[i] = [1], b"\0\0\0\0"
            return join_weights(m, data, fix_checksum=True)
        return join_weights(m, data)

    return mutated()


def test_actor_killed_learner_trains_on_and_restarted_actor_rejoins(processes, tmp_path):
    c = Cluster(processes, tmp_path)
    wait_for(lambda: (s := c.stats()) and s["actors_alive"] == 2 and s["weights_version"] > 2,
             120, "both actors alive and training")
    kill9(c.actors[1])
    gone = wait_for(lambda: (s := c.stats()) and s["actors_alive_ids"] == [0] and s, 30,
                    "the learner to see actor 1 gone (liveliness)")
    wait_for(lambda: (s := c.stats()) and s["updates"] > gone["updates"] + 5
             and s["weights_version"] > gone["weights_version"], 60,
             "the learner to keep training with actor 1 gone")
    assert c.learner.poll() is None and c.actors[0].poll() is None
    version_at_restart = c.stats()["weights_version"]
    c.actors[1] = c.start_actor(1, name="actor-1-restarted")
    back = wait_for(lambda: (s := c.stats()) and s["actors_alive_ids"] == [0, 1]
                    and s["actors"]["1"]["weights_version"] >= version_at_restart and s, 90,
                    "the restarted actor 1 to rejoin and fly the learner's latest weights")
    assert back["updates"] > gone["updates"]
    for proc in (*c.actors.values(), c.learner):
        assert processes.stop(proc) == 0


def test_learner_killed_repeatedly_resumes_and_checkpoints_stay_readable(processes, tmp_path):
    """kill -9 the learner 10 times at random moments while it checkpoints after every flight;
    each --resume continues from the last checkpoint; the actors carry on without restart.
    The latest 12 checkpoints are kept (all of them would be about 1 GB), so the deletion of
    older ones is killed into as well."""
    c = Cluster(processes, tmp_path, checkpoint_every=1, keep_checkpoints=12)
    wait_for(lambda: len(ckpt.list_checkpoints(c.run_dir)) >= 2, 120, "the first checkpoints")
    rng = random.Random(0)
    before = None
    for kill in range(10):
        wait_for(c.stats_of_current_learner, 60, f"learner start {kill} to write its stats")
        time.sleep(rng.uniform(0.0, 1.0))  # the scenario: a random moment of the run
        kill9(c.learner)
        latest = ckpt.list_checkpoints(c.run_dir)[-1]
        before = ckpt.load_checkpoint(latest)["counters"]
        c.restart_learner()
        first = wait_for(c.stats_of_current_learner, 60, f"resumed learner {kill + 1}")
        for name in ("env_steps", "flights", "updates", "transitions_received"):
            assert first[name] >= before[name], (kill, name, first[name], before[name])
        assert first["weights_version"] > before["weights_version"]
    wait_for(lambda: (s := c.stats_of_current_learner()) and s["updates"] > before["updates"]
             and s["actors_alive"] == 2, 90, "the last resumed learner to train on")
    assert all(a.poll() is None for a in c.actors.values()), "an actor died"
    for proc in (*c.actors.values(), c.learner):  # first: a running learner prunes old files
        assert processes.stop(proc) == 0
    found = ckpt.list_checkpoints(c.run_dir)
    assert len(found) >= 10
    for path in found:  # none ever half-written (temp file + fsync + rename)
        assert ckpt.load_checkpoint(path)["flights"] == int(path.stem.split("-")[1])


def test_fuzzed_messages_on_every_topic_are_counted_and_dropped(processes, tmp_path):
    """Thousands of malformed messages (hypothesis) on everything the learner and the actors
    subscribe to: nobody crashes, each is counted once, the actors keep flying."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import strategies as st

    from common.network import QNetwork
    from common.protocol import routes, wire
    from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

    fuzz_port = free_port()
    c = Cluster(processes, tmp_path, actors=0)
    c.actors = {i: c.start_actor(i, extra=["--connect", f"tcp/127.0.0.1:{fuzz_port}"])
                for i in range(2)}
    start = wait_for(lambda: (s := c.stats()) and s["actors_alive"] == 2
                     and s["weights_version"] > 1 and s, 120, "both actors training")
    assert start["messages_rejected"] == 0
    templates = _templates()
    shapes = {n: tuple(t.shape) for n, t in QNetwork().state_dict().items()}  # as the actors
    ns = c.ns
    learner_keys = [*(routes.TRANSITIONS.key(ns, i) for i in (0, 1, 7)),
                    f"{ns}/transitions/x", f"{ns}/transitions/007", routes.EPISODES.key(ns, 0),
                    routes.EPISODES.key(ns, 3), f"{ns}/episodes/-1", routes.EVAL_REPORTS.key(ns)]

    def learner_accepts(key, payload):
        """What the learner does with it (its routes' checks): True if valid (then we do not
        send it)."""
        for route in (routes.TRANSITIONS, routes.EPISODES, routes.EVAL_REPORTS):
            if zenoh.KeyExpr(route.pattern(ns)).intersects(zenoh.KeyExpr(key)):
                accepted: list = []
                route.handler(ns, accepted.append, lambda rejected: None)(key, payload)
                return bool(accepted)
        return False

    def actor_accepts(payload):
        try:
            wire.decode_weights(payload).check_shapes(shapes)
            return True
        except wire.WireError:
            return False

    sent = {"learner": 0, "weights": 0, "skipped_valid": 0}
    fuzz_settings = settings(database=None, deadline=None, phases=[Phase.generate],
                             suppress_health_check=list(HealthCheck), derandomize=True)
    config = make_zenoh_config(listen=[f"tcp/127.0.0.1:{fuzz_port}"], connect=[c.endpoint])
    # A receiver slowed down by a busy machine makes a BLOCK publisher wait; after Zenoh's
    # default 5 s it would close the link and lose what is queued. The fuzzer waits instead.
    config.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                        str(120_000_000))  # microseconds
    with ZenohTransport.open(config) as fuzzer:
        # Publish only once the learner and both actors are connected to us (their tokens
        # follow their subscriptions on the same link, so those are known too).
        wait_for(lambda: len({str(r.ok.key_expr) for r in fuzzer.session.liveliness().get(
            f"{ns}/alive/**", timeout=1.0) if r.ok is not None}) == 3, 60,
            "the learner and both actors to reach the fuzzer")

        @settings(fuzz_settings, max_examples=2500)
        @given(key=st.sampled_from(learner_keys), payload=_bad_messages(st, templates))
        def fuzz_learner(key, payload):
            if learner_accepts(key, payload):
                sent["skipped_valid"] += 1
                return
            fuzzer.publish(key, payload)
            sent["learner"] += 1
            if sent["learner"] % PACE == 0:
                # Closed loop: never more than PACE messages in flight. On a busy machine a
                # learner that falls behind blocks Zenoh's reader (backpressure), and a BLOCK
                # publisher stuck over 5 s has its link closed: the fuzzer's messages, unlike
                # transitions, carry no sequence number to count such a loss by.
                wait_for(lambda: (s := c.stats()) and s["messages_rejected"] >= sent["learner"],
                         60, f"the learner to count the first {sent['learner']} messages")

        @settings(fuzz_settings, max_examples=100)
        @given(payload=_mutated_weights(st, templates))
        def fuzz_weights(payload):
            if actor_accepts(payload):
                sent["skipped_valid"] += 1
                return
            fuzzer.publish(routes.WEIGHTS.key(ns), payload)
            sent["weights"] += 1

        fuzz_learner()
        fuzz_weights()
        # Each actor reports its rejected weights in its episode summaries; the fuzzer's
        # session stays open meanwhile (closing it drops what is still queued).
        wait_for(lambda: (s := c.stats()) and all(
            s["actors"][str(i)]["weights_rejected"] >= sent["weights"] for i in range(2)),
            120, f"both actors to reject the {sent['weights']} bad weights")
    print(f"fuzzer sent {sent}")
    assert sent["learner"] >= 2000 and sent["weights"] >= 90, sent
    final = wait_for(lambda: (s := c.stats()) and s["messages_rejected"] >= sent["learner"]
                     and s, 120, f"the learner to count {sent['learner']} rejected messages")
    assert final["messages_rejected"] == sent["learner"], (final["rejected_by_reason"], sent)
    assert set(final["rejected_by_reason"]) <= wire.REASONS | {"key"}
    # The actors keep flying (and training goes on) after the storm.
    wait_for(lambda: (s := c.stats()) and all(
        s["actors"][str(i)]["received"] > final["actors"][str(i)]["received"] for i in range(2))
        and s["weights_version"] > final["weights_version"], 60, "the actors to fly on")
    assert all(p.poll() is None for p in (c.learner, *c.actors.values())), "a process died"
    for actor in c.actors.values():
        assert processes.stop(actor) == 0
        summary = last_json_line(processes.output(actor))
        assert summary["weights_rejected"] == sent["weights"], (summary, sent)
    reported = c.stats()["actors"]
    assert all(reported[str(i)]["weights_rejected"] == sent["weights"] for i in range(2)), reported
    assert processes.stop(c.learner) == 0
    assert c.stats()["messages_rejected"] == sent["learner"]
