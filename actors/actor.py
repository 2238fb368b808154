"""The actor (docs/design.md §3.6): env + navigator + ε-greedy copy of the DQN.

An actor flies training-split flights (a share `hard_fraction` of them, drawn per flight, on
the `train-hard` layouts), a share `demo_fraction` of them (drawn per flight) piloted by the
planner that knows the layout instead of its network: demonstrations, sent like any flight;
every flight is, until the learner has counted `demo_steps` env steps (pre-training). With
`demo_hard_fraction`, the planner's flights draw their layouts' split by it instead.
On a share `expert_labels` of its network's steps it asks the same planner what it would do
and sends that action with the transition (DAgger's labels on the learner's own states).
Each env step's new 80x80 frame travels once, in small batches of one episode
(`wire.TransitionBatch`) published with backpressure (the route's BLOCK), each transition
numbered so the learner can count any loss. Weights arrive by push (`ns/weights`) and, at start
and whenever no new version came for `max_weights_lag_s`, by pull (`ns/weights/latest`), like
Acme's `VariableClient`. When the learner restarts, the actor keeps flying with the weights it
has (what it sends meanwhile is counted lost by the new learner), and Zenoh reconnects by
itself.

ε and pacing follow `common.schedule`: the actor flies with the ε the weights carry (or its
Ape-X ε_i), and, with `pace_actors`, waits before a step that would take the cluster past the
weights' `env_steps_allowed`. A learner that says nothing new for `max_weights_lag_s` is not
waited for: the actor flies on unpaced until the next weights arrive.

The actor's rank (for ε_i) and the cluster's size (for pacing) come from the learner: every
weights version lists the actors alive, and the actor's rank is its id's place among them.
An actor needs no rank of its own, only an id unique in the cluster (`routes.new_actor_id`
makes one). When the learner announces that the run is finished (`ns/finished`), the actor
sends what it holds and returns.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.wrappers import StickyAction

from common.config import TrainConfig
from common.contracts import Closeable, Transport
from common.ensemble import network_of
from common.metrics import Metric, counter, gauge
from common.network import greedy_actions, load_named_arrays
from common.protocol import routes, wire
from common.runtime import RateLimitedLog
from common.schedule import Pacer, actor_epsilon, cluster_epsilon
from common.sim.env import QuadNavEnv
from common.sim.planner import PlannerPilot
from common.spec import NO_ACTION

log = logging.getLogger("quadnav.actor")


@dataclass
class ActorStats:
    transitions_sent: int = 0
    episodes: int = 0
    weights_version: int = -1
    weights_rejected: int = 0
    env_steps: int = 0
    demo_flights: int = 0
    """Flights flown to the end by the planner (`demo_fraction`)."""
    expert_labels: int = 0
    """Steps of the network's flights the planner labelled with its action (`expert_labels`)."""
    paused_s: float = 0.0
    """Seconds spent waiting for training to catch up (`pace_actors`)."""
    rank: int = 0
    cluster_size: int = 1
    """This actor's rank among the actors the latest weights list (itself included), and
    how many they are."""
    finished: bool = False
    """The learner announced the end of the run."""


class Actor:
    """A `common.contracts.Role`: `start()`, `run(stop)` (weights first), `close()`."""

    def __init__(self, cfg: TrainConfig, transport: Transport, actor_id: int, *,
                 namespace: str = routes.DEFAULT_NAMESPACE, seed: int = 0,
                 max_episodes: int | None = None) -> None:
        self.cfg, self.transport, self.id = cfg, transport, routes.check_actor_id(actor_id)
        self.max_episodes = max_episodes
        """Stop after this many flights (None: fly until stopped)."""
        self.ns = routes.check_namespace(namespace)
        self.env = QuadNavEnv(split="train", **asdict(cfg.policy_env),
                              depth_noise=cfg.depth_noise, dropout=cfg.dropout,
                              clearance_penalty=cfg.clearance_penalty,
                              clearance_margin=cfg.clearance_margin,
                              collision_penalty=cfg.collision_penalty)
        self.stepper: gym.Env = (StickyAction(self.env, cfg.sticky_actions)
                                 if cfg.sticky_actions else self.env)
        """What the flights step: `env`, or `env` repeating an action (`sticky_actions`)."""
        self.model = network_of(cfg).eval()
        self.shapes = {n: tuple(t.shape) for n, t in self.model.state_dict().items()}
        self.stats = ActorStats()
        self.pilot = (PlannerPilot(self.env)
                      if cfg.demo_fraction > 0.0 or cfg.demo_steps > 0 or cfg.expert_labels > 0.0
                      else None)
        """Flies the demonstration flights (`demo_steps`, `demo_fraction`) and labels steps
        (`expert_labels`)."""
        self._demo = False  # the planner flies this flight
        self.pacer = Pacer()
        self._rng = np.random.default_rng([seed, actor_id])
        self._env_seed = int(self._rng.integers(2**31))
        self._learner_epsilon = cluster_epsilon(cfg, 0)  # the ε the running weights carry
        self._learner_steps = 0  # the learner's env steps at the running weights
        self._new_weights = threading.Event()
        self._finished = threading.Event()
        self._standby = network_of(cfg).eval()
        self._load_lock = threading.Lock()
        self._model_lock = threading.Lock()
        self._weights_at = time.monotonic()
        self._on_weights = routes.WEIGHTS.handler(self.ns, self._swap_in, self._reject)
        self._log = RateLimitedLog(log)
        self._handles: list[Closeable] = []
        self._seq = 0
        self._episode = 0
        self._batch: list[tuple[np.ndarray, np.ndarray, int, float, bool, bool, int]] = []
        self._first_frame: np.ndarray | None = None
        self._first_state: np.ndarray | None = None
        self._started_at = self._heard_at = time.monotonic()
        self.health_timeout = 60.0
        """`health` fails after this many seconds without a weights message."""

    # --- life cycle ----------------------------------------------------------------------

    def start(self) -> None:
        self._handles += [
            routes.FINISHED.subscribe(self.transport, self.ns, self._on_finished, self._reject),
            self.transport.subscribe(routes.WEIGHTS.key(self.ns), self._on_weights),
            routes.ALIVE_ACTOR.declare(self.transport, self.ns, self.id),
        ]

    def run(self, stop: threading.Event) -> None:
        """Wait for weights, then fly until `stop` is set, the learner announces the end, or
        `max_episodes` flights are flown; then send what is pending."""
        if not self.wait_for_weights(stop):
            return
        obs, info = self.stepper.reset(seed=self._env_seed, options=self._next_flight())
        self._begin_episode(obs, info)
        episode_return, steps = 0.0, 0
        while not (stop.is_set() or self._finished.is_set()):
            if time.monotonic() - self._weights_at > self.cfg.max_weights_lag_s:
                self._pull_weights(timeout=0.5)
                self._weights_at = time.monotonic()  # try again after another period
            if self.cfg.pace_actors and not self._pace(stop):
                break
            action, expert = self._act(obs, info)
            obs, reward, terminated, truncated, info = self.stepper.step(action)
            episode_return, steps = episode_return + reward, steps + 1
            self.stats.env_steps += 1
            self._batch.append((obs[-1], info["flight_state"], action, reward, terminated,
                                truncated, expert))
            if terminated or truncated or len(self._batch) >= self.cfg.transition_batch:
                self._flush()
            if terminated or truncated:
                self.stats.demo_flights += self._demo
                self._summarise(steps, episode_return, info, truncated)
                if self.max_episodes is not None and self.stats.episodes >= self.max_episodes:
                    break
                obs, info = self.stepper.reset(options=self._next_flight())
                self._begin_episode(obs, info)
                episode_return, steps = 0.0, 0
        self._flush()
        if not self._finished.is_set():  # a finished learner wants nothing more
            self.drain()

    def wait_for_weights(self, stop: threading.Event) -> bool:
        """Pull the latest weights until some arrive (True) or `stop` is set (False)."""
        next_note = time.monotonic() + 5.0
        while not (stop.is_set() or self._finished.is_set()):
            if self.stats.weights_version < 0:
                self._pull_weights(timeout=1.0)
            if self.stats.weights_version >= 0:
                return True
            if time.monotonic() >= next_note:
                log.info("actor %d: waiting for the learner's weights", self.id)
                next_note = time.monotonic() + 5.0
            stop.wait(0.2)
        return False

    def drain(self, timeout: float = 2.0) -> None:
        """Wait until what was published has left: a Zenoh session closed right after a put
        drops what is still queued, and the learner cannot count a lost *last* batch (no later
        sequence number shows the gap). A query to the learner travels behind the transitions
        on the same link and is answered after its subscriber took them, so its answer means
        they arrived (bounded: no learner, no wait beyond `timeout`)."""
        if self.stats.transitions_sent:
            self.transport.query(routes.WEIGHTS_LATEST.key(self.ns), timeout=timeout)

    def metrics(self) -> list[Metric]:
        """`--metrics-port`'s figures (`common.metrics`)."""
        s = self.stats
        return [
            counter("env_steps", "Env steps this actor took.", s.env_steps),
            counter("flights", "Training flights this actor flew to the end.", s.episodes),
            counter("demo_flights", "Training flights the planner flew (demo_fraction).",
                    s.demo_flights),
            counter("expert_labels", "Steps the planner labelled (expert_labels).",
                    s.expert_labels),
            counter("transitions_sent", "Transitions this actor published.",
                    s.transitions_sent),
            counter("weights_rejected", "Malformed weights messages dropped.",
                    s.weights_rejected),
            counter("paused_seconds", "Seconds spent waiting for training (pacing).",
                    s.paused_s),
            gauge("weights_version", "The weights version this actor flies (-1: none).",
                  s.weights_version),
            gauge("weights_age_seconds", "Seconds since a weights message last arrived.",
                  time.monotonic() - self._heard_at),
            gauge("epsilon", "The exploration rate this actor flies with.", self.epsilon()),
            gauge("actor_rank", "This actor's rank among the live actors.", s.rank),
            gauge("cluster_size", "Live actors, as the learner last listed them.",
                  s.cluster_size),
        ]

    def health(self) -> str | None:
        """Unhealthy when no weights message arrived for `health_timeout` s."""
        silent = time.monotonic() - self._heard_at
        if silent > self.health_timeout:
            return f"no weights from the learner for {silent:.0f} s"
        return None

    def close(self) -> None:
        for h in reversed(self._handles):
            h.close()
        self._handles.clear()
        self.env.close()

    # --- acting --------------------------------------------------------------------------

    def epsilon(self) -> float:
        """The ε this actor flies with now (`common.schedule.actor_epsilon`)."""
        return actor_epsilon(self._learner_epsilon, self.stats.rank, self.stats.cluster_size,
                             self.cfg.per_actor_eps)

    def _pace(self, stop: threading.Event) -> bool:
        """Wait while one more step would take the cluster past the running weights'
        `env_steps_allowed`; False if `stop` was set meanwhile."""
        if self.pacer.may_step(self.stats.env_steps, self.stats.cluster_size):
            return True
        self._flush()  # the learner must see our steps to train on them
        self._new_weights.clear()
        while not self.pacer.may_step(self.stats.env_steps, self.stats.cluster_size):
            if stop.is_set() or self._finished.is_set():
                return False
            if time.monotonic() - self._weights_at > self.cfg.max_weights_lag_s:
                log.warning("actor %d: no new weights for %.0f s; flying on unpaced", self.id,
                            self.cfg.max_weights_lag_s)
                self.pacer.release()
                break
            began = time.monotonic()
            self._new_weights.wait(0.1)
            self._new_weights.clear()
            self.stats.paused_s += time.monotonic() - began
        return True

    def _act(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[int, int]:
        """The step's action and the planner's for the same observation (`NO_ACTION`: none
        asked or given)."""
        flight_state = info["flight_state"]
        if self._demo:
            assert self.pilot is not None
            action = self.pilot.act(obs, info["navigator_turn_deg"], flight_state, False)
            return action, action
        expert = NO_ACTION
        if self.cfg.expert_labels > 0.0 and self._rng.random() < self.cfg.expert_labels:
            assert self.pilot is not None
            advice = self.pilot.advise()
            if advice is not None:
                expert = advice
                self.stats.expert_labels += 1
        if self._rng.random() < self.epsilon():
            return int(self._rng.integers(self.env.action_space.n)), expert
        with self._model_lock:
            return int(greedy_actions(self.model, obs[None], flight_state[None])[0]), expert

    def _next_flight(self) -> dict[str, str] | None:
        """Who flies the next flight, and the reset options of its split.

        The planner flies it until the learner has counted `demo_steps` env steps, then for a
        share `demo_fraction`; a share `hard_fraction` of the flights are on `train-hard`, or
        `demo_hard_fraction` of the planner's where it is set. Each share draws only where it
        is on, in that order, so a run without one keeps the random stream it had without it."""
        hard = self.cfg.hard_fraction > 0.0 and self._rng.random() < self.cfg.hard_fraction
        drawn = self.pilot is not None and self._rng.random() < self.cfg.demo_fraction
        self._demo = drawn or self._learner_steps < self.cfg.demo_steps
        if self._demo and self.cfg.demo_hard_fraction > 0.0:
            hard = self._rng.random() < self.cfg.demo_hard_fraction
        if self.cfg.hard_fraction <= 0.0 and self.cfg.demo_hard_fraction <= 0.0:
            return None  # the paper's: every flight on `train`
        return {"split": "train-hard" if hard else "train"}

    # --- publishing ----------------------------------------------------------------------

    def _begin_episode(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """A new flight (`_next_flight` chose who flies it): its first observation."""
        self._first_frame, self._first_state = obs[-1], info["flight_state"]
        self._batch.clear()

    def _flush(self) -> None:
        if not self._batch:
            return
        frames, states, actions, rewards, terminated, truncated, experts = zip(*self._batch,
                                                                              strict=True)
        batch = wire.TransitionBatch(
            actor=self.id, weights_version=self.stats.weights_version, seq=self._seq,
            episode=self._episode, first_frame=self._first_frame,
            first_state=self._first_state,
            frames=np.stack(frames), states=np.stack(states), actions=np.array(actions, np.uint8),
            rewards=np.array(rewards, np.float32), terminated=np.array(terminated),
            truncated=np.array(truncated), experts=np.array(experts, np.uint8))
        routes.TRANSITIONS.publish(self.transport, self.ns, batch)
        n = len(self._batch)
        self._seq += n
        self.stats.transitions_sent += n
        self._first_frame = self._first_state = None
        self._batch.clear()
        if batch.done:
            self._episode += 1

    def _summarise(self, steps: int, episode_return: float, info: dict,
                   truncated: bool) -> None:
        self.stats.episodes += 1
        elapsed = max(time.monotonic() - self._started_at, 1e-9)
        routes.EPISODES.publish(self.transport, self.ns, wire.EpisodeSummary(
            actor=self.id, episode=self.stats.episodes - 1, steps=steps,
            episode_return=float(episode_return), collided=bool(info["collided"]),
            reached_goal=bool(info["reached_goal"]), truncated=bool(truncated),
            transitions_sent=self.stats.transitions_sent,
            weights_version=self.stats.weights_version, epsilon=float(self.epsilon()),
            steps_per_s=self.stats.env_steps / elapsed,
            weights_rejected=self.stats.weights_rejected, demonstration=self._demo))

    # --- weights and the end ---------------------------------------------------------------

    def _reject(self, rejected: routes.Rejected) -> None:
        if rejected.key != routes.FINISHED.key(self.ns):
            self.stats.weights_rejected += 1
        self._log.warning(rejected.key, "actor %d: rejected message on %s: %s", self.id,
                          rejected.key, rejected.error)

    def _on_finished(self, msg: wire.RunFinished) -> None:
        if not self._finished.is_set():
            log.info("actor %d: the learner finished the run (%d flights); stopping", self.id,
                     msg.flights)
        self.stats.finished = True
        self._finished.set()

    def _swap_in(self, weights: wire.Weights) -> None:
        """Transport thread: load checked weights into the standby network and swap it in.

        Loading here rather than in the acting loop means a new version runs from the next
        forward pass on, not one env step later. Two networks: the acting loop only ever uses
        `self.model`; the swap waits for a forward pass in progress (`_model_lock`), so the
        network being loaded is never the one in use.
        """
        try:
            weights.check_shapes(self.shapes)
        except wire.WireError as e:
            self._reject(routes.Rejected(routes.WEIGHTS.key(self.ns), e))
            return
        self._heard_at = time.monotonic()
        with self._load_lock:  # a push and a pull may arrive together
            # Newer means a higher version, or fewer env steps: a learner started afresh
            # (not resumed) numbers its versions from 1 again.
            fresh_run = weights.env_steps < self._learner_steps
            if weights.version <= self.stats.weights_version and not fresh_run:
                return
            with torch.no_grad():
                load_named_arrays(self._standby, weights.tensors, share=True)
            with self._model_lock:
                self.model, self._standby = self._standby, self.model
                self.stats.weights_version = weights.version
                self.stats.rank, self.stats.cluster_size = rank_of(self.id, weights.actors)
                self._learner_steps = weights.env_steps
                self._learner_epsilon = weights.epsilon
                self.pacer.on_weights(weights.env_steps, weights.env_steps_allowed,
                                      self.stats.env_steps)
                self._weights_at = time.monotonic()
        self._new_weights.set()
        self._on_swapped(weights.version)

    def _on_swapped(self, version: int) -> None:
        """Hook: `version` now runs (the weights-latency benchmark acknowledges here)."""

    def _pull_weights(self, timeout: float) -> None:
        key = routes.WEIGHTS_LATEST.key(self.ns)
        payload = self.transport.query(key, timeout=timeout)
        if payload is not None:
            self._on_weights(key, payload)


def rank_of(actor: int, alive: tuple[int, ...]) -> tuple[int, int]:
    """`actor`'s rank among the `alive` ids with its own added, and how many they are."""
    ids = sorted({*alive, actor})
    return ids.index(actor), len(ids)

