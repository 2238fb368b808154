"""What test flights yield: one flight's result, the metrics of paper §IV, the record of one
evaluation (docs/design.md §4).

Pure functions of plain data, so the maths is unit-tested on hand-made flights, like the TD
loss.

- **collision rate**: the share of flights that ended in a collision (paper §IV-C, Fig. 3;
  "collision percentage refers to how many flights that has happened collision");
- **success rate** (goal reached) and **timeout rate** (step limit): our additions, so the
  three outcomes sum to 1;
- **reward per step**: each flight's total reward divided by its steps, averaged over flights,
  with the standard error of that mean (paper Fig. 4: "the line on point is standard error of
  reward in each flights"): sample std (ddof=1) / sqrt(n), 0 for a single flight;
- **mean steps** per flight;
- **why flights failed** (`failures`): the share of flights that collided with each kind of
  thing (an obstacle's kind, "house", "ground", "ceiling"), and how high above the goal the
  timed-out flights ended on average (a policy that flew over the obstacles and circles
  above the goal, which it cannot see, times out there).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from common.spec import DEFAULT_CAMERA, MAX_STEPS, POLICY_ENV_KEYS, TURN_DEG

Outcome = Literal["collision", "goal", "timeout"]
OUTCOMES: tuple[Outcome, ...] = ("collision", "goal", "timeout")

#: The metrics `compute_metrics` returns, in report order.
METRIC_KEYS = ("collision_rate", "success_rate", "timeout_rate", "reward_per_step_mean",
               "reward_per_step_stderr", "steps_mean")


@dataclass(frozen=True)
class FlightResult:
    """One test flight: which one (`index`, it fixes the flight's seeds), how it ended, how long
    it took and the sum of its rewards."""

    index: int
    outcome: Outcome
    steps: int
    total_reward: float
    hit: str | None = None
    """What a collision touched (`QuadNavEnv`'s `info["hit"]`); None: other outcomes, or not
    known."""
    height_above_goal_m: float = 0.0
    """Where the flight ended: its height minus the goal's."""
    trace: dict[str, Any] | None = field(default=None, compare=False, repr=False)
    """Every step of the flight when it was flown with a trace (`evaluator.trace`)."""

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, not {self.outcome!r}")
        if self.hit is not None and self.outcome != "collision":
            raise ValueError(f"only a collision hits something, not a flight to {self.outcome}")
        if self.steps < 1:
            raise ValueError(f"a flight has at least one step, got {self.steps}")

    @property
    def reward_per_step(self) -> float:
        return self.total_reward / self.steps


def compute_metrics(flights: Sequence[FlightResult]) -> dict[str, float]:
    """The metrics of a set of test flights (see the module docstring), `METRIC_KEYS`."""
    n = len(flights)
    if n == 0:
        raise ValueError("no flights to summarise")
    counts = {k: sum(f.outcome == k for f in flights) for k in OUTCOMES}
    per_step = [f.reward_per_step for f in flights]
    mean = math.fsum(per_step) / n
    if n > 1:
        variance = math.fsum((x - mean) ** 2 for x in per_step) / (n - 1)  # ddof = 1
        stderr = math.sqrt(variance / n)
    else:
        stderr = 0.0
    return {
        "collision_rate": counts["collision"] / n,
        "success_rate": counts["goal"] / n,
        "timeout_rate": counts["timeout"] / n,
        "reward_per_step_mean": mean,
        "reward_per_step_stderr": stderr,
        "steps_mean": math.fsum(f.steps for f in flights) / n,
    }


def failures(flights: Sequence[FlightResult]) -> dict[str, Any]:
    """Why flights failed: `collision_by_hit` (kind -> share of all flights, largest first)
    and `timeout_height_m` (mean height above the goal where timed-out flights ended; None
    without timeouts)."""
    n = len(flights)
    if n == 0:
        raise ValueError("no flights to summarise")
    hits = Counter(f.hit or "unknown" for f in flights if f.outcome == "collision")
    heights = [f.height_above_goal_m for f in flights if f.outcome == "timeout"]
    return {"collision_by_hit": {k: c / n for k, c in hits.most_common()},
            "timeout_height_m": round(math.fsum(heights) / len(heights), 3) if heights
            else None}


def short_name(checkpoint: str) -> str:
    """A checkpoint path's file name; a baseline's or a service's name as it is."""
    if checkpoint.startswith(("baseline:", "service:")):
        return checkpoint
    return Path(checkpoint).name


#: Evaluations are comparable (one curve) only when these agree.
PROTOCOL_KEYS = ("flights", "split", "scene", "seed", "epsilon", *POLICY_ENV_KEYS,
                 "depth_noise", "dropout")


@dataclass(frozen=True)
class Evaluation:
    """One policy's test flights: one entry of `report.json`, in its order. The first fields
    are the report's required keys (rates are fractions in [0, 1]); `PROTOCOL_KEYS` say how
    the flights were flown; the last say where the policy came from and how fast it flew."""

    checkpoint: str
    """The checkpoint's resolved path, ``baseline:<name>`` or ``service:<endpoint>``."""
    flights_trained: int
    flights: int
    split: str
    seed: int
    epsilon: float
    collision_rate: float
    success_rate: float
    timeout_rate: float
    reward_per_step_mean: float
    reward_per_step_stderr: float
    steps_mean: float
    scene: str | None = None
    camera: str = DEFAULT_CAMERA
    max_steps: int = MAX_STEPS
    depth_noise: float = 0.0
    """The camera's depth noise during the flights (relative; 0 in reports before it)."""
    dropout: float = 0.0
    """The camera's pixel dropout during the flights (0 in reports before it)."""
    navigator_climb: float = 0.0
    """The navigator's climb during the flights, m/s at most (the policy's training one; 0 in
    reports before it)."""
    turn_deg: float = TURN_DEG
    """The actions' wide turn during the flights (the policy's training one; 15 in reports
    before it)."""
    weights_version: int = -1
    env_steps: int = 0
    workers: int = 1
    elapsed_s: float = 0.0
    flights_per_s: float = 0.0
    collision_by_hit: dict[str, float] = field(default_factory=dict)
    """`failures`: the share of the flights that collided with each kind of thing (empty in
    reports before it)."""
    timeout_height_m: float | None = None
    """`failures`: the timed-out flights' mean final height above the goal."""

    @property
    def label(self) -> str:
        """The checkpoint's file name, ``baseline:<name>`` or ``service:<endpoint>``."""
        return short_name(self.checkpoint)

    @property
    def is_baseline(self) -> bool:
        return self.checkpoint.startswith("baseline:")

    def protocol(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in PROTOCOL_KEYS}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Evaluation:
        """From a report's JSON; unknown keys are ignored, a missing required one or a
        wrong type is a `ValueError`."""
        known = {f.name: f for f in dataclasses.fields(cls)}
        try:
            evaluation = cls(**{k: v for k, v in data.items() if k in known})
        except TypeError as e:
            raise ValueError(f"not an evaluation: {e}") from None
        for name in (*METRIC_KEYS, "epsilon"):
            value = getattr(evaluation, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"evaluation field {name} must be a number, not {value!r}")
        if not isinstance(evaluation.checkpoint, str):
            raise ValueError(f"evaluation checkpoint must be a string: {evaluation.checkpoint!r}")
        return evaluation
