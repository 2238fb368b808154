"""The metrics every role serves, and the dashboard that shows them, agree."""

from __future__ import annotations

import json
import re
from pathlib import Path

from prometheus_client import CollectorRegistry, generate_latest
from support.episodes import an_episode

from actors.actor import Actor
from common.config import load_config
from common.metrics import PREFIX
from common.transport.memory import InMemoryBus, InMemoryTransport
from evaluator.evaluate import EvalOptions
from evaluator.follow import Follower
from evaluator.metrics import Evaluation
from learner.ledger import ActorTrack
from learner.service import Learner

DASHBOARD = Path(__file__).resolve().parents[2] / "deploy" / "grafana" / "quadnav-dashboard.json"


def scrape(role) -> str:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(type("C", (), {"collect": lambda self: role.metrics()})())
    return generate_latest(registry).decode()


def served(role) -> set[str]:
    return {line.split("{")[0].split(" ")[0] for line in scrape(role).splitlines()
            if line and not line.startswith("#")}


def test_every_metric_on_the_dashboard_is_served_and_named_quadnav(tmp_path):
    cfg = load_config("smoke")
    bus = InMemoryBus()
    with InMemoryTransport(bus) as t1, InMemoryTransport(bus) as t2, \
            InMemoryTransport(bus) as t3:
        learner = Learner(cfg, t1, tmp_path / "run")
        learner.ledger.join(4)
        learner.ledger.actors[4] = ActorTrack(flying_version=1)
        learner.ledger.reject("garbage")
        learner.stats_out.on_episode(an_episode(actor=4, collided=True, episode_return=-3.0),
                                     env_steps=20)
        actor = Actor(cfg, t2, 4)
        follower = Follower(tmp_path / "run", tmp_path / "eval", EvalOptions(flights=1), t3)
        follower._last = Evaluation(
            checkpoint="c", flights_trained=3, flights=1, split="test", seed=0, epsilon=0.0,
            collision_rate=0.0, success_rate=1.0, timeout_rate=0.0, reward_per_step_mean=1.0,
            reward_per_step_stderr=0.0, steps_mean=30.0)
        try:
            names = served(learner) | served(actor) | served(follower)
            learned = scrape(learner).splitlines()
        finally:
            learner.weights.close()
            learner._dir_lock.close()
            actor.close()
    assert names and all(n.startswith(PREFIX) for n in names)
    assert {"quadnav_env_steps_total", "quadnav_updates_total",
            "quadnav_transitions_received_total", "quadnav_transitions_lost_total",
            "quadnav_messages_rejected_total", "quadnav_replay_size", "quadnav_weights_version",
            "quadnav_actors_alive", "quadnav_replay_ratio", "quadnav_actor_policy_lag_versions",
            "quadnav_actor_policy_lag_seconds", "quadnav_recent_collision_rate",
            "quadnav_recent_success_rate", "quadnav_episode_return_mean"} <= names
    # the one training flight so far collided
    assert {"quadnav_recent_collision_rate 1.0", "quadnav_recent_success_rate 0.0",
            "quadnav_episode_return_mean -3.0"} <= set(learned)
    panels = json.loads(DASHBOARD.read_text())["panels"]
    shown = {m for p in panels for t in p["targets"]
             for m in re.findall(r"quadnav_[a-z_]+", t["expr"])}
    assert shown and shown <= names, shown - names
