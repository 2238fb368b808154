"""The key space and the routes (common/protocol/routes.py): one place for every key, its codec
and its congestion policy; receivers get checked, typed messages."""

from __future__ import annotations

import numpy as np
import pytest

from common.protocol import routes, wire
from common.transport.memory import InMemoryBus, InMemoryTransport


def test_key_space():
    r = routes
    assert r.TRANSITIONS.key("quadnav", 3) == "quadnav/transitions/3"
    assert r.TRANSITIONS.pattern("a/b") == "a/b/transitions/*"
    assert (r.EPISODES.key("q", 0), r.EPISODES.pattern("q")) == ("q/episodes/0", "q/episodes/*")
    assert (r.WEIGHTS.key("q"), r.WEIGHTS_LATEST.key("q")) == ("q/weights", "q/weights/latest")
    assert (r.CHECKPOINTS.key("q"), r.EVAL_REPORTS.key("q")) == ("q/checkpoints",
                                                                "q/eval_reports")
    assert (r.ALIVE_ACTOR.key("q", 5), r.ALIVE_ACTOR.pattern("q")) == ("q/alive/actor/5",
                                                                      "q/alive/actor/*")
    assert (r.ALIVE_LEARNER.key("q"), r.ALIVE_EVALUATOR.key("q")) == ("q/alive/learner",
                                                                     "q/alive/evaluator")
    assert r.everything("q") == "q/**"
    # every topic that must arrive blocks rather than drops
    assert all(route.block for route in (r.TRANSITIONS, r.EPISODES, r.WEIGHTS, r.CHECKPOINTS,
                                         r.EVAL_REPORTS))


@pytest.mark.parametrize("ns", ["", "a//b", "/a", "a/", "a*", "a/**", "a$b", "a#", "a?b",
                                "a b", "é", None, 3])
def test_bad_namespaces_rejected(ns):
    with pytest.raises(ValueError):
        routes.TRANSITIONS.key(ns, 0)


@pytest.mark.parametrize("actor", [-1, True, 1.0, "1", None])
def test_bad_actor_ids_rejected(actor):
    with pytest.raises(ValueError):
        routes.TRANSITIONS.key("q", actor)


def test_a_per_actor_key_needs_an_actor_and_a_shared_one_refuses_it():
    with pytest.raises(ValueError):
        routes.WEIGHTS.key("q", 1)
    with pytest.raises(ValueError):
        routes.ALIVE_ACTOR.key("q")


def _batch(actor: int) -> wire.TransitionBatch:
    return wire.TransitionBatch(
        actor=actor, seq=0, episode=0, first_frame=None, frames=np.zeros((1, 80, 80), np.uint8),
        actions=np.zeros(1, np.uint8), rewards=np.zeros(1, np.float32),
        terminated=np.zeros(1, bool), truncated=np.zeros(1, bool))


def test_a_route_delivers_typed_messages_and_rejects_with_the_reason():
    bus = InMemoryBus()
    receiver, sender = InMemoryTransport(bus), InMemoryTransport(bus)
    got: list[wire.TransitionBatch] = []
    rejected: list[routes.Rejected] = []
    routes.TRANSITIONS.subscribe(receiver, "q", got.append, rejected.append)
    routes.TRANSITIONS.publish(sender, "q", _batch(3))  # on actor 3's own key
    sender.publish(routes.TRANSITIONS.key("q", 4), wire.encode(_batch(3)))  # 3 on 4's key
    sender.publish(routes.TRANSITIONS.key("q", 5), b"\x93garbage")
    sender.publish(routes.TRANSITIONS.key("q", 5), wire.encode(wire.CheckpointAnnouncement(
        "x.pt", 1, 2, 3)))  # another kind
    assert [(type(m), m.actor) for m in got] == [(wire.TransitionBatch, 3)]
    assert [(r.key, r.reason) for r in rejected] == [
        ("q/transitions/4", "value"), ("q/transitions/5", "garbage"),
        ("q/transitions/5", "kind")]


def test_a_token_watch_reports_actor_ids_and_ignores_other_keys():
    bus = InMemoryBus()
    learner, actor = InMemoryTransport(bus), InMemoryTransport(bus)
    joins: list[int] = []
    leaves: list[int] = []
    routes.ALIVE_ACTOR.watch(learner, "q", joins.append, leaves.append)
    token = routes.ALIVE_ACTOR.declare(actor, "q", 12)
    for odd in ("q/alive/actor/012", "q/alive/actor/x", "q/alive/actor/-1"):
        actor.declare_token(odd)  # not an actor id: never reported
    routes.ALIVE_ACTOR.declare(actor, "qq", 1)  # another namespace
    token.close()
    assert (joins, leaves) == ([12], [12])
    with pytest.raises(ValueError):
        routes.ALIVE_LEARNER.watch(learner, "q", joins.append, leaves.append)
