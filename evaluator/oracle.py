"""Which test flights can the action set fly at all? A planner that knows the layout.

    python -m evaluator.oracle --split test-hard --flights 1000

The DQN steers with 13 actions, and the navigator makes every step's heading the goal's
bearing plus the DQN's turn (at most 15° either way, or `--turn-deg` as a run's `turn_deg`
sets it; docs/design.md §1.5). So no policy can turn away from the goal by more than that,
whatever it sees. This module asks, for each of the evaluator's flights (the same layouts and
starts, seeded per index), whether *any* sequence of those actions reaches the goal without
touching anything: `common.sim.planner.plan`, a best-first search over the actions with the
layout known, for an ideal drone.

The drone it plans for is ideal, so the answer is a floor for every policy: a flight it cannot
fly is, to the search's resolution, out of reach of every policy with the real, slower-turning
drone; a flight it can fly may still be out of reach for a policy that sees only depth frames.
Each flight is flyable (a path found), unflyable (every reachable cell tried) or undecided (the
budget of `--expansions` states ran out).

    python -m evaluator.oracle --fly --split test-hard --flights 100

flies the same planner on the real drone instead, as a pilot that knows the layout
(`common.sim.planner.PlannerPilot`): before each step it plans again from where the drone is
and takes the first action, planning for a wider body and with a margin, since the real drone
turns and climbs later than the ideal one. Its collision rate is what this planner achieves, a
bar for the DQN that is not a floor.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import TypeVar

import numpy as np

from common import cli
from common.sim.env import QuadNavEnv
from common.sim.planner import (
    FLY_ABOVE,
    FLY_EXPANSIONS,
    FLY_MARGIN,
    FLY_RADIUS,
    PlannerPilot,
    Verdict,
    plan,
)
from common.sim.scene import SPLITS
from common.sim.solids import RADIUS
from common.spec import TURN_DEG, check_turn
from evaluator.metrics import FlightResult, compute_metrics, failures
from evaluator.protocol import FlightSettings, flight_seeds, fly

T = TypeVar("T")



def _flights(split: str, flights: int, progress: bool,
             each: Callable[[QuadNavEnv, int], T], turn_deg: float = TURN_DEG) -> list[T]:
    """`each(env, i)` for flights 0..flights-1 with one env on `split` (its actions' wide turn
    `turn_deg`); `each` resets it to flight i of the evaluator's protocol (`flight_seeds`)."""
    env = QuadNavEnv(split=split, camera="fast", turn_deg=turn_deg)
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
                 radius: float = RADIUS, progress: bool = True,
                 turn_deg: float = TURN_DEG) -> list[Verdict]:
    """`plan` for each of the evaluator's flights 0..flights-1 on `split` (the same layouts
    and starts as `evaluator --split SPLIT --seed SEED`), with the actions' wide turn
    `turn_deg`."""

    def each(env: QuadNavEnv, i: int) -> Verdict:
        env.reset(seed=flight_seeds(seed, i)[0])
        return plan(env.scene, env.state.position, expansions=expansions, radius=radius,
                    index=i, turn_deg=turn_deg)

    return _flights(split, flights, progress, each, turn_deg)


def fly_planned(env: QuadNavEnv, index: int, *, seed: int = 0, radius: float = FLY_RADIUS,
                margin: float = FLY_MARGIN, above: float = FLY_ABOVE,
                expansions: int = FLY_EXPANSIONS) -> FlightResult:
    """Flight `index` of the evaluator's protocol (`evaluator.protocol.fly`) flown by a
    `PlannerPilot` on the real drone: what knowing the layout achieves with the 13 actions
    and the drone's own dynamics, for this planner."""
    pilot = PlannerPilot(env, radius=radius, margin=margin, above=above, expansions=expansions)
    settings = FlightSettings(split=env.split, env=env.policy_env, seed=seed)
    return fly(env, pilot, settings, index)


def summary(verdicts: list[Verdict]) -> dict[str, float]:
    """Each outcome's share of the flights, %, and the mean steps of the paths found."""
    n = len(verdicts)
    shares = {k: 100.0 * sum(v.outcome == k for v in verdicts) / n
              for k in ("flyable", "unflyable", "undecided")}
    steps = [v.steps for v in verdicts if v.steps is not None]
    return {**shares, "flights": n, "path_steps_mean": float(np.mean(steps)) if steps else 0.0}


def _turns(turn_deg: float) -> str:
    return "" if turn_deg == TURN_DEG else f" (turns {turn_deg:g}° and {turn_deg / 3:g}°)"


def main(argv: list[str] | None = None) -> int:
    parser = cli.Parser(prog="python -m evaluator.oracle", description=__doc__)
    parser.add_argument("--split", choices=SPLITS, default="test")
    parser.add_argument("--flights", type=cli.positive_int, default=1000)
    parser.add_argument("--seed", type=cli.non_negative_int, default=0,
                        help="the evaluator's seed: flight i is its flight i")
    parser.add_argument("--fly", action="store_true",
                        help="fly the planner on the real drone instead, planning again before "
                             f"each step ({FLY_RADIUS:g} m radius, {FLY_MARGIN:g} m margin, "
                             f"{FLY_ABOVE:g} m over box tops; about 2 s a flight)")
    parser.add_argument("--expansions", type=cli.positive_int,
                        help=f"states searched per plan (default 20,000; {FLY_EXPANSIONS:,} with "
                             "--fly)")
    parser.add_argument("--radius", type=cli.positive_float, metavar="M",
                        help=f"the drone's radius (default {RADIUS:g}, the body's inscribed "
                             f"circle; {FLY_RADIUS:g} with --fly)")
    parser.add_argument("--turn-deg", type=float, default=TURN_DEG, metavar="DEG",
                        help=f"the actions' wide turn (default {TURN_DEG:g}; the narrow one is a "
                             "third of it), as a run's turn_deg sets it")
    parser.add_argument("--out", type=Path, metavar="FILE.json", help="each flight's outcome")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        turn_deg = check_turn(args.turn_deg)
    except ValueError as e:
        parser.error(str(e))
    progress = not args.no_progress
    if args.fly:
        radius = FLY_RADIUS if args.radius is None else args.radius
        budget = args.expansions or FLY_EXPANSIONS
        results = _flights(args.split, args.flights, progress, lambda env, i:
                           fly_planned(env, i, seed=args.seed, radius=radius, expansions=budget),
                           turn_deg)
        m, why = compute_metrics(results), failures(results)
        hits = ", ".join(f"{k} {100 * v:.1f} %" for k, v in why["collision_by_hit"].items())
        print(f"{args.split}, {len(results)} flights (seed {args.seed}), the planner flying the "
              f"drone{_turns(turn_deg)}: collision {100 * m['collision_rate']:.1f} %, success "
              f"{100 * m['success_rate']:.1f} %, timeout {100 * m['timeout_rate']:.1f} %"
              + (f"; collisions by what was hit: {hits}" if hits else ""))
        record = {"mode": "fly", "radius_m": radius, "expansions": budget,
                  "turn_deg": turn_deg, **m, **why,
                  "flights": [{k: v for k, v in asdict(r).items() if k != "trace"}
                             for r in results]}
    else:
        radius = RADIUS if args.radius is None else args.radius
        budget = args.expansions or 20_000
        verdicts = plan_flights(args.split, args.flights, seed=args.seed, expansions=budget,
                                radius=radius, progress=progress, turn_deg=turn_deg)
        s = summary(verdicts)
        print(f"{args.split}, {s['flights']} flights (seed {args.seed}), an ideal drone of "
              f"{radius:g} m radius with the 13 actions{_turns(turn_deg)}: "
              f"flyable {s['flyable']:.1f} %, "
              f"unflyable {s['unflyable']:.1f} %, undecided {s['undecided']:.1f} %; "
              f"the paths found take {s['path_steps_mean']:.1f} steps on average")
        record = {"mode": "plan", "radius_m": radius, "expansions": budget,
                  "turn_deg": turn_deg, **s,
                  "verdicts": [asdict(v) for v in verdicts]}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "seed": args.seed, **record},
                                       indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
