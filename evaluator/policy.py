"""What flies the test flights: a checkpoint's value network, a baseline, or a policy service.

A `Policy` is plain, picklable data (named float32 arrays, as on the wire, or the service's
address) so it can be handed to `spawn`ed worker processes; each worker makes its `Pilot` from
it, which chooses every action of its flights. Loading a checkpoint checks everything a worker
would trip on later -- readable file, a state dict that fits `QNetwork` exactly, finite
weights, a sane camera and step limit -- so a bad file fails once, up front, with one line
naming it, instead of as a traceback from a worker.

An ensemble (`from_checkpoint` of several files, or a policy file of several networks) is
networks of one run flying as one: each action is the argmax of the mean of their Q-values
(`common.ensemble.QEnsemble`); it keeps the last checkpoint's name, with ``#ensemble-K`` when
it is made here, and its training counts.

Baselines (docs/design.md §4): `navigator` takes action 12 ("go forward": DQN turn 0, level)
at every step, i.e. the navigator alone; `untrained` is a freshly initialised `QNetwork`
(seeded, so every worker and every run flies the same untrained network).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import nn

from common.ensemble import flying
from common.network import QNetwork, named_arrays, q_values
from common.protocol import routes
from common.protocol.checkpoint import PolicyCheckpoint, combine, load_policy
from common.spec import FORWARD, TURN_DEG, PolicyEnv

BASELINES = ("navigator", "untrained")


@dataclass(frozen=True, eq=False)
class Policy:
    """A network's weights (None: the navigator alone) and where they came from."""

    name: str
    """The checkpoint's resolved path, ``baseline:<name>`` or ``service:<endpoint>``."""
    weights: dict[str, np.ndarray] | None
    flights_trained: int
    """Training flights behind the weights (0 for baselines)."""
    env: PolicyEnv = PolicyEnv()
    """The env settings it was trained in: its flights fly in them, as its network expects
    (the evaluator may be told another camera or step limit)."""
    weights_version: int = -1
    env_steps: int = 0
    service: str | None = None
    """The Zenoh endpoint of a policy service (`quadnav serve`) that chooses the actions."""
    namespace: str = routes.DEFAULT_NAMESPACE
    """The service's namespace."""
    ensemble_with: tuple[dict[str, np.ndarray], ...] = ()
    """Further networks whose Q-values are averaged with `weights`'s (`ensemble`); empty:
    `weights` alone."""
    pessimism: float = 0.0
    """An ensemble's actions: the argmax of the mean less this many standard deviations of
    its networks' Q-values (`common.ensemble.QEnsemble`); 0: of the mean."""

    def network(self) -> nn.Module | None:
        """A `QNetwork` (a `QEnsemble` of them for an ensemble) in eval mode holding the
        weights; None without weights."""
        if self.weights is None:
            return None
        return flying(*self.ensemble_with, self.weights, pessimism=self.pessimism)

    def pilot(self, device: str = "cpu") -> Pilot:
        """What chooses the actions, in this process; a network computes on `device`."""
        if self.service is not None:
            from evaluator.remote import ServicePilot  # opens a Zenoh session

            return ServicePilot(self.service, self.namespace)
        model = self.network()
        return NavigatorPilot() if model is None else NetworkPilot(model.to(device))


class Pilot(Protocol):
    """Chooses each action of a flight."""

    def act(self, obs: np.ndarray, navigator_turn_deg: float, flight_state: np.ndarray,
            new_flight: bool) -> int:
        """The action for observation `obs` (4, 80, 80) and its flight state (3,)
        (`common.spec.FLIGHT_STATE`); `new_flight` at a flight's first."""

    def close(self) -> None: ...


class NavigatorPilot:
    """The navigator alone: "go forward" (level, no DQN turn) at every step."""

    def act(self, obs: np.ndarray, navigator_turn_deg: float, flight_state: np.ndarray,
            new_flight: bool) -> int:
        return FORWARD

    def close(self) -> None:
        pass


@dataclass
class NetworkPilot:
    """The network's greedy action (paper §III-C)."""

    model: nn.Module
    """A `QNetwork` or a `QEnsemble`."""
    last_q_values: np.ndarray | None = None
    """The Q-values the last action was chosen from (`evaluator --trace` records them)."""

    def act(self, obs: np.ndarray, navigator_turn_deg: float, flight_state: np.ndarray,
            new_flight: bool) -> int:
        self.last_q_values = q_values(self.model, obs[None], flight_state[None])[0]
        return int(self.last_q_values.argmax())

    def close(self) -> None:
        pass


def baseline(name: str, seed: int = 0) -> Policy:
    """The `navigator` or `untrained` baseline, in the default `PolicyEnv` (that of checkpoints
    whose config lacks them, too)."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r} (known: {', '.join(BASELINES)})")
    weights = None
    if name == "untrained":
        with torch.random.fork_rng(devices=[]):  # leave the caller's RNG alone
            torch.manual_seed(seed)
            weights = named_arrays(QNetwork())
    return Policy(name=f"baseline:{name}", weights=weights, flights_trained=0)


def from_checkpoint(*paths: str | Path) -> Policy:
    """The network that flies of a learner checkpoint or policy file, checked
    (`load_policy`); of several, in training order, those networks flying as one
    (`from_policy`). `CheckpointError` naming the file when one cannot fly; `ValueError` when
    they were not trained to fly alike."""
    return from_policy([load_policy(p) for p in paths])


def from_policy(members: list[PolicyCheckpoint]) -> Policy:
    """Loaded checkpoints (in training order) flying as one
    (`common.protocol.checkpoint.combine`), named by the last (``NAME#ensemble-K`` for
    several); `ValueError` when they were not trained to fly alike."""
    c = combine(members)
    return Policy(name=ensemble_name(str(c.path.resolve()), len(members)), weights=c.weights,
                  flights_trained=c.flights_trained, env=c.env, weights_version=c.weights_version,
                  env_steps=c.env_steps, ensemble_with=c.ensemble_with)


def from_service(endpoint: str, namespace: str = routes.DEFAULT_NAMESPACE) -> Policy:
    """The policy a service flies, as its card says (`ConnectionError` if it does not answer)."""
    from evaluator.remote import ServicePilot

    pilot = ServicePilot(endpoint, namespace)
    try:
        card = pilot.card()
    finally:
        pilot.close()
    env = PolicyEnv(camera=card["camera"]["mode"], max_steps=card["max_steps"],
                    navigator_climb=card.get("navigator_climb_m_s", 0.0),
                    turn_deg=card.get("turn_deg", TURN_DEG))
    return Policy(name=f"service:{endpoint}", weights=None,
                  flights_trained=card["flights_trained"], env=env,
                  weights_version=card["weights_version"], service=endpoint,
                  namespace=namespace)


def ensemble_name(name: str, k: int) -> str:
    """What an ensemble of `k` checkpoints ending with `name` is called: ``NAME#ensemble-K``
    (`name` itself for one)."""
    return name if k == 1 else f"{name}#ensemble-{k}"
