"""What one test flight yields, and the per-checkpoint metrics of paper §IV (SPEC §4).

Pure functions of plain data, so the maths is unit-tested on hand-made flights
(`tests/test_evaluator.py`), like the TD loss (STYLE.md §2).

- **collision rate**: the share of flights that ended in a collision (paper §IV-C, Fig. 3;
  "collision percentage refers to how many flights that has happened collision");
- **success rate** (goal reached) and **timeout rate** (step limit): our additions, so the
  three outcomes sum to 1;
- **reward per step**: each flight's total reward divided by its steps, averaged over flights,
  with the standard error of that mean (paper Fig. 4: "the line on point is standard error of
  reward in each flights"): sample std (ddof=1) / sqrt(n), 0 for a single flight;
- **mean steps** per flight.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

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

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, not {self.outcome!r}")
        if self.steps < 1:
            raise ValueError(f"a flight has at least one step, got {self.steps}")

    @property
    def reward_per_step(self) -> float:
        return self.total_reward / self.steps


def compute_metrics(flights: Sequence[FlightResult]) -> dict[str, float]:
    """The SPEC §4 metrics of a set of test flights (see the module docstring)."""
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
