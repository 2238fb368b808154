"""Which test flights can the action set fly at all? A planner that knows the layout.

    python -m evaluator.oracle --split test-hard --flights 1000

The DQN steers with 13 actions, and the navigator makes every step's heading the goal's
bearing plus the DQN's turn (at most 15° either way; docs/design.md §1.5). So no policy can
turn away from the goal by more than 15°, whatever it sees. This module asks, for each of
the evaluator's flights (the same layouts and starts, seeded per index), whether *any*
sequence of those actions reaches the goal without touching anything, by a best-first search
over the actions with the layout known (the state nearest the goal first).

The drone it plans for is ideal, so the answer is a floor for every policy: it turns to each
step's heading at once and flies the step's velocity exactly (2 m/s along it, ±1 m/s up or
down, for 0.5 s), and it is a disc of 0.25 m radius (the 0.5 m body's inscribed circle) and
0.12 m high (`--radius` makes it wider). A flight it cannot fly is, to the search's resolution,
out of reach of every policy with the real, slower-turning drone; a flight it can fly may still
be out of reach for a policy that sees only depth frames. The search keeps one state per cell
of 0.1 m × 0.1 m × 0.25 m and gives up after `--expansions` states, so a flight is flyable (a
path found), unflyable (every reachable cell tried) or undecided (the budget ran out).

    python -m evaluator.oracle --fly --split test-hard --flights 100

flies the same planner on the real drone instead, as a pilot that knows the layout: before
each step it plans again from where the drone is and takes the first action, planning for a
wider body and with a margin, since the real drone turns and climbs later than the ideal one.
Its collision rate is what this planner achieves, a bar for the DQN that is not a floor.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from common import cli
from common.sim.env import QuadNavEnv
from common.sim.scene import SPLITS, Scene
from common.sim.solids import RADIUS, Solids
from common.spec import (
    ACTIONS,
    DECISION_PERIOD,
    FORWARD,
    FORWARD_SPEED,
    GOAL_RADIUS,
    MAX_STEPS,
    VERTICAL_SPEED,
)
from evaluator.metrics import FlightResult, compute_metrics, failures
from evaluator.protocol import FlightSettings, flight_seeds, fly

T = TypeVar("T")

CELL = np.array([0.1, 0.1, 0.25])
"""The search keeps one state per cell of this size, m."""
SAMPLES = 10
"""Points checked along each step's 1 m segment."""
_STEP_3D = math.hypot(FORWARD_SPEED, VERTICAL_SPEED) * DECISION_PERIOD
"""The farthest one step goes, m: the search's heuristic divides by it (admissible)."""
FLY_RADIUS, FLY_MARGIN, FLY_ABOVE = 0.36, 1.0, 0.5
"""What `fly_planned` plans for, m: the body's half-diagonal (0.354 m), a margin of 1 m that
it keeps from solids where it can, and 0.5 m over box tops, since the real drone turns and
climbs later than the ideal one."""
MARGIN_COST = 5.0
"""Steps of cost per metre a planned step passes nearer to a solid than `margin`."""
_TURNS = np.radians([a.turn_deg for a in ACTIONS])
_CLIMBS = np.array([VERTICAL_SPEED * int(a.altitude) for a in ACTIONS]) * DECISION_PERIOD
_T = np.linspace(1.0 / SAMPLES, 1.0, SAMPLES)


@dataclass(frozen=True)
class Verdict:
    index: int
    outcome: str
    """`flyable`, `unflyable` or `undecided`."""
    steps: int | None
    """The steps of the path found, where flyable (not always the fewest)."""
    expanded: int
    first_action: int | None = None
    """The path's first action, where flyable; where undecided, the first action towards the
    most promising state searched."""


def plan(scene: Scene, start: tuple[float, float, float], *, max_steps: int = MAX_STEPS,
         expansions: int = 20_000, radius: float = RADIUS, margin: float = 0.0,
         above: float = 0.0, index: int = 0) -> Verdict:
    """Whether some sequence of the actions flies the ideal drone from `start` to the goal
    within `max_steps` without touching anything (best-first over the actions; the module).
    With a `margin` (m), each step passing nearer than that to a solid costs
    `MARGIN_COST` steps per metre short, so the path found keeps its distance where it can;
    `above` (m) is the height it keeps over the tops of cubes, walls and houses."""
    solids, goal = Solids(scene, radius, above), np.asarray(scene.goal, float)

    def h(p: np.ndarray) -> float:
        return max(0.0, float(np.linalg.norm(p - goal)) - GOAL_RADIUS) / _STEP_3D

    p0 = np.asarray(start, float)
    # (priority, steps, tie, position, first action, margin cost so far)
    frontier = [(h(p0), 0, 0, tuple(p0), -1, 0.0)]
    seen = {tuple(np.floor(p0 / CELL).astype(int))}
    expanded = tie = 0
    best = (math.inf, None)  # the lowest priority pushed, and its first action
    while frontier and expanded < expansions:
        _, steps, _, p, first, cost = heapq.heappop(frontier)
        expanded += 1
        if steps >= max_steps:
            continue
        here = np.asarray(p)
        bearing = math.atan2(goal[1] - here[1], goal[0] - here[0])
        heading = bearing + _TURNS
        step = np.stack([FORWARD_SPEED * DECISION_PERIOD * np.cos(heading),
                         FORWARD_SPEED * DECISION_PERIOD * np.sin(heading), _CLIMBS], -1)
        path = here + _T[None, :, None] * step[:, None, :]  # (actions, samples, 3)
        gap = solids.clearance(path)
        clear = ~solids.hit(path, gap).any(-1)
        short = MARGIN_COST * np.maximum(margin - gap.min(-1), 0.0)  # 0 without a margin
        for action in np.flatnonzero(clear):
            nxt, via = path[action, -1], int(action) if first < 0 else first
            if np.linalg.norm(nxt - goal) <= GOAL_RADIUS:
                return Verdict(index, "flyable", steps + 1, expanded, via)
            key = tuple(np.floor(nxt / CELL).astype(int))
            if key in seen:
                continue
            seen.add(key)
            tie += 1
            c = cost + float(short[action])
            priority = h(nxt) + c
            heapq.heappush(frontier, (priority, steps + 1, tie, tuple(nxt), via, c))
            if priority < best[0]:
                best = (priority, via)
    if frontier:  # the budget ran out: the way to the most promising state so far
        return Verdict(index, "undecided", None, expanded, best[1])
    return Verdict(index, "unflyable", None, expanded)


def _flights(split: str, flights: int, progress: bool,
             each: Callable[[QuadNavEnv, int], T]) -> list[T]:
    """`each(env, i)` for flights 0..flights-1 with one env on `split`; `each` resets it to
    flight i of the evaluator's protocol (`flight_seeds`)."""
    env = QuadNavEnv(split=split, camera="fast")
    out = []
    try:
        indices = range(flights)
        if progress:
            from tqdm import tqdm

            indices = tqdm(indices, desc=f"planning {split}", unit="flight")
        for i in indices:
            out.append(each(env, i))
    finally:
        env.close()
    return out


def plan_flights(split: str, flights: int, *, seed: int = 0, expansions: int = 20_000,
                 radius: float = RADIUS, progress: bool = True) -> list[Verdict]:
    """`plan` for each of the evaluator's flights 0..flights-1 on `split` (the same layouts
    and starts as `evaluator --split SPLIT --seed SEED`)."""

    def each(env: QuadNavEnv, i: int) -> Verdict:
        env.reset(seed=flight_seeds(seed, i)[0])
        return plan(env.scene, env.state.position, expansions=expansions, radius=radius,
                    index=i)

    return _flights(split, flights, progress, each)


class PlannerPilot:
    """A pilot that knows the layout: before each step it plans again (`plan`) from where
    `env`'s drone is, and takes the first action of the path found, or of the way to the most
    promising state searched (the forward action where there is none)."""

    def __init__(self, env: QuadNavEnv, *, radius: float = FLY_RADIUS,
                 margin: float = FLY_MARGIN, above: float = FLY_ABOVE,
                 expansions: int = 2_000) -> None:
        self.env, self.expansions = env, expansions
        self.radius, self.margin, self.above = radius, margin, above

    def act(self, obs: np.ndarray, navigator_turn_deg: float, flight_state: np.ndarray,
            new_flight: bool) -> int:
        env = self.env
        verdict = plan(env.scene, tuple(env.state.position),
                       max_steps=env.max_steps - env.state.steps, expansions=self.expansions,
                       radius=self.radius, margin=self.margin, above=self.above)
        return FORWARD if verdict.first_action is None else verdict.first_action

    def close(self) -> None:
        pass


def fly_planned(env: QuadNavEnv, index: int, *, seed: int = 0, radius: float = FLY_RADIUS,
                margin: float = FLY_MARGIN, above: float = FLY_ABOVE,
                expansions: int = 2_000) -> FlightResult:
    """Flight `index` of the evaluator's protocol (`evaluator.protocol.fly`) flown by a
    `PlannerPilot` on the real drone: what knowing the layout achieves with the 13 actions
    and the drone's own dynamics, for this planner."""
    pilot = PlannerPilot(env, radius=radius, margin=margin, above=above, expansions=expansions)
    settings = FlightSettings(split=env.split, max_steps=env.max_steps, seed=seed)
    return fly(env, pilot, settings, index)


def summary(verdicts: list[Verdict]) -> dict[str, float]:
    """Each outcome's share of the flights, %, and the mean steps of the paths found."""
    n = len(verdicts)
    shares = {k: 100.0 * sum(v.outcome == k for v in verdicts) / n
              for k in ("flyable", "unflyable", "undecided")}
    steps = [v.steps for v in verdicts if v.steps is not None]
    return {**shares, "flights": n, "path_steps_mean": float(np.mean(steps)) if steps else 0.0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluator.oracle", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--split", choices=SPLITS, default="test")
    parser.add_argument("--flights", type=cli.positive_int, default=1000)
    parser.add_argument("--seed", type=cli.non_negative_int, default=0,
                        help="the evaluator's seed: flight i is its flight i")
    parser.add_argument("--fly", action="store_true",
                        help="fly the planner on the real drone instead, planning again before "
                             f"each step ({FLY_RADIUS:g} m radius, {FLY_MARGIN:g} m margin, "
                             f"{FLY_ABOVE:g} m over box tops; ~5 s a hard flight)")
    parser.add_argument("--expansions", type=cli.positive_int,
                        help="states searched per plan (default 20,000; 2,000 with --fly)")
    parser.add_argument("--radius", type=cli.positive_float, metavar="M",
                        help=f"the drone's radius (default {RADIUS:g}, the body's inscribed "
                             f"circle; {FLY_RADIUS:g} with --fly)")
    parser.add_argument("--out", type=Path, metavar="FILE.json", help="each flight's outcome")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    progress = not args.no_progress
    if args.fly:
        radius = FLY_RADIUS if args.radius is None else args.radius
        budget = args.expansions or 2_000
        results = _flights(args.split, args.flights, progress, lambda env, i:
                           fly_planned(env, i, seed=args.seed, radius=radius, expansions=budget))
        m, why = compute_metrics(results), failures(results)
        hits = ", ".join(f"{k} {100 * v:.1f} %" for k, v in why["collision_by_hit"].items())
        print(f"{args.split}, {len(results)} flights (seed {args.seed}), the planner flying the "
              f"drone: collision {100 * m['collision_rate']:.1f} %, success "
              f"{100 * m['success_rate']:.1f} %, timeout {100 * m['timeout_rate']:.1f} %"
              + (f"; collisions by what was hit: {hits}" if hits else ""))
        record = {"mode": "fly", "radius_m": radius, "expansions": budget, **m, **why,
                  "flights": [asdict(r) for r in results]}
    else:
        radius = RADIUS if args.radius is None else args.radius
        budget = args.expansions or 20_000
        verdicts = plan_flights(args.split, args.flights, seed=args.seed, expansions=budget,
                                radius=radius, progress=progress)
        s = summary(verdicts)
        print(f"{args.split}, {s['flights']} flights (seed {args.seed}), an ideal drone of "
              f"{radius:g} m radius with the 13 actions: flyable {s['flyable']:.1f} %, "
              f"unflyable {s['unflyable']:.1f} %, undecided {s['undecided']:.1f} %; "
              f"the paths found take {s['path_steps_mean']:.1f} steps on average")
        record = {"mode": "plan", "radius_m": radius, "expansions": budget, **s,
                  "verdicts": [asdict(v) for v in verdicts]}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "seed": args.seed, **record},
                                       indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
