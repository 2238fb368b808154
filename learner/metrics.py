"""The learner's Prometheus metrics (`--metrics-port`, `common.metrics`): its figures of now,
the same counts and recent training flights' rates `learner_stats.json` holds, under
`quadnav_*` names."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from common.metrics import Metric, counter, gauge
from learner.stats import RECENT_FLIGHTS

__all__ = ["Metric", "learner_metrics"]

_COUNTERS = (
    ("env_steps", "Env steps received from all actors (one per valid transition)."),
    ("flights", "Training flights (episodes) that ended."),
    ("updates", "Gradient updates made."),
    ("transitions_received", "Transitions that arrived valid."),
    ("transitions_lost", "Transitions an actor sent that never arrived (sequence gaps)."),
    ("transitions_dropped", "Transitions received whose episode could not be rebuilt."),
    ("target_syncs", "Copies of the value network into the target network."),
    ("resets", "Resets of the networks (reset_every)."),
)
_GAUGES = (
    ("replay_size", "Transitions in the replay buffer."),
    ("weights_version", "The newest weights version published."),
    ("actors_alive", "Actors whose liveliness token the learner sees."),
    ("updates_behind", "Updates the replay ratio allows that are not made yet."),
    ("pretraining_left", "Pre-training updates (demo_updates) still to make while the actors "
     "wait."),
    ("epsilon", "The exploration rate of the schedule now."),
)

_RECENT = (
    ("recent_collision_rate", f"The share of the network's last {RECENT_FLIGHTS} training "
     "flights (exploration included) that collided."),
    ("recent_success_rate", f"The share of the network's last {RECENT_FLIGHTS} training "
     "flights that reached the goal."),
    ("episode_return_mean", f"The mean return of the network's last {RECENT_FLIGHTS} training "
     "flights."),
    ("recent_planner_collision_rate", f"The share of the planner's last {RECENT_FLIGHTS} "
     "demonstration flights (demo_fraction) that collided."),
)


def learner_metrics(figures: dict[str, Any], lag: Callable[[int], tuple[int, float]],
                    update_every: int) -> list[Metric]:
    """The metrics of `Learner.figures()`; `lag(version)` gives an actor's policy lag."""
    out = [counter(name, doc, figures[name]) for name, doc in _COUNTERS]
    out.append(counter("messages_rejected", "Malformed messages dropped, by reason.",
                       {(r,): n for r, n in sorted(figures["rejected_by_reason"].items())},
                       labels=("reason",)))
    out += [gauge(name, doc, figures[name]) for name, doc in _GAUGES]
    trainable, updates = figures["trainable_steps"], figures["updates"]
    out.append(gauge("replay_ratio", "Updates made per env step on the replay ratio's clock "
                     "(the preset asks for 1 / update_every).",
                     updates / trainable if trainable else 0.0))
    out.append(gauge("replay_ratio_target", "1 / update_every: the replay ratio the preset "
                     "asks for.", 1.0 / update_every))
    if figures["loss"] is not None:
        out.append(gauge("loss", "The last update's loss.", figures["loss"]))
    out += [gauge(name, doc, figures[name]) for name, doc in _RECENT
            if figures.get(name) is not None]  # none before the first flight
    alive = {str(a) for a in figures["actors_alive_ids"]}
    lags = {actor: lag(track["flying_version"]) for actor, track in figures["actors"].items()
            if actor in alive}
    out.append(gauge("actor_policy_lag_versions", "How many weights versions behind the "
                     "newest each live actor flies (from its latest batch).",
                     {(a,): v for a, (v, _) in lags.items()}, labels=("actor",)))
    out.append(gauge("actor_policy_lag_seconds", "Seconds since a newer weights version than "
                     "the one each live actor flies was made (0: it flies the newest).",
                     {(a,): s for a, (_, s) in lags.items()}, labels=("actor",)))
    return out
