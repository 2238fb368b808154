"""A planner that knows the layout: the best-first search over the 13 actions behind
`python -m evaluator.oracle`, and a pilot that flies it on the real drone.

`plan` asks whether *any* sequence of the actions flies an ideal drone from a position to the
goal without touching anything, by a best-first search with the layout known (the state nearest
the goal first). The navigator makes every step's heading the goal's bearing plus the action's
turn (at most 15° either way, or a run's `turn_deg`; docs/design.md §1.5), and the drone
planned for is ideal: it turns to each step's heading at once and flies the step's velocity
exactly (2 m/s along it, ±1 m/s up or down, for 0.5 s), a disc of 0.25 m radius (the 0.5 m
body's inscribed circle) and 0.12 m high unless `radius` says otherwise. The search keeps one
state per cell of 0.1 m × 0.1 m × 0.25 m and gives up after `expansions` states, so a flight is
flyable (a path found), unflyable (every reachable cell tried) or undecided (the budget ran
out).

Given the drone's velocity, `plan` models the real drone instead: a first-order lag of each
step's velocity behind the one commanded, with the velocity loop's time constant (1/3 s), so
that a climb or a turn starts to tell as late as it does in the physics.

`PlannerPilot` plans again before each step of a real flight, from where the drone is and how
fast it flies, and takes the first action. The evaluator's oracle measures it (`--fly`), the
actors fly it for their demonstration flights (`demo_fraction`) and ask it for labels on their
network's flights (`expert_labels`, docs/design.md §3.6).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from common.sim.env import QuadNavEnv
from common.sim.quadcopter import Gains
from common.sim.scene import Scene
from common.sim.solids import RADIUS, Solids
from common.spec import (
    ACTIONS,
    DECISION_PERIOD,
    FORWARD,
    FORWARD_SPEED,
    GOAL_RADIUS,
    MAX_STEPS,
    TURN_DEG,
    VERTICAL_SPEED,
    action_table,
)

CELL = np.array([0.1, 0.1, 0.25])
"""The search keeps one state per cell of this size, m."""
SAMPLES = 10
"""Points checked along each step's 1 m segment."""
_STEP_3D = math.hypot(FORWARD_SPEED, VERTICAL_SPEED) * DECISION_PERIOD
"""The farthest one step goes, m: the search's heuristic divides by it (admissible)."""
FLY_RADIUS, FLY_MARGIN, FLY_ABOVE = 0.36, 1.0, 0.5
"""What `PlannerPilot` plans for first, m: the body's half-diagonal (0.354 m), a margin of 1 m that
it keeps from solids where it can, and 0.5 m over box tops, since the real drone turns and
climbs later than the ideal one."""
FLY_EXPANSIONS = 6_000
"""States `PlannerPilot` searches per plan: with 2,000 the search ran out before a wall 13 m
ahead and the pilot flew level into it (100 `train` flights: 7 collisions, 3 with 6,000)."""
MARGIN_COST = 5.0
"""Steps of cost per metre a planned step passes nearer to a solid than `margin`."""
_CLIMBS = np.array([VERTICAL_SPEED * int(a.altitude) for a in ACTIONS]) * DECISION_PERIOD
_T = np.linspace(1.0 / SAMPLES, 1.0, SAMPLES)
LAG = 1.0 / Gains().velocity
"""s: the time constant of the drone's velocity loop (`common.sim.quadcopter.Gains`), which
`plan` models with a `velocity`."""
_LAGGED = LAG * (1.0 - np.exp(-_T * DECISION_PERIOD / LAG))
"""m per m/s of velocity error: how far behind the commanded path each sample is."""
_DECAY = math.exp(-DECISION_PERIOD / LAG)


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
         above: float = 0.0, index: int = 0,
         velocity: tuple[float, float, float] | None = None,
         turn_deg: float = TURN_DEG) -> Verdict:
    """Whether some sequence of the actions flies the ideal drone from `start` to the goal
    within `max_steps` without touching anything (best-first over the actions; the module).
    With a `margin` (m), each step passing nearer than that to a solid costs
    `MARGIN_COST` steps per metre short, so the path found keeps its distance where it can;
    `above` (m) is the height it keeps over the tops of cubes, walls and houses. With the
    drone's `velocity` (m/s, world frame), the drone planned for is the real one's first-order
    model instead: its velocity goes to each step's with the controller's time constant
    (`LAG`), from that velocity on, so a climb or a turn takes effect as late as it does.
    `turn_deg` is the actions' wide turn (`common.spec.action_table`)."""
    solids, goal = Solids(scene, radius, above), np.asarray(scene.goal, float)
    turns = np.radians([a.turn_deg for a in action_table(turn_deg)])

    def h(p: np.ndarray) -> float:
        return max(0.0, float(np.linalg.norm(p - goal)) - GOAL_RADIUS) / _STEP_3D

    p0 = np.asarray(start, float)
    v0 = None if velocity is None else tuple(float(v) for v in velocity)
    # (priority, steps, tie, position, first action, margin cost so far, velocity)
    frontier = [(h(p0), 0, 0, tuple(p0), -1, 0.0, v0)]
    seen = {tuple(np.floor(p0 / CELL).astype(int))}
    expanded = tie = 0
    best = (math.inf, None)  # the lowest priority pushed, and its first action
    while frontier and expanded < expansions:
        _, steps, _, p, first, cost, v = heapq.heappop(frontier)
        expanded += 1
        if steps >= max_steps:
            continue
        here = np.asarray(p)
        bearing = math.atan2(goal[1] - here[1], goal[0] - here[0])
        heading = bearing + turns
        step = np.stack([FORWARD_SPEED * DECISION_PERIOD * np.cos(heading),
                         FORWARD_SPEED * DECISION_PERIOD * np.sin(heading), _CLIMBS], -1)
        if v is None:  # the ideal drone: each step's velocity at once
            path = here + _T[None, :, None] * step[:, None, :]  # (actions, samples, 3)
            ends = None
        else:  # v(t) = v_c + (v - v_c) e^(-t / LAG), integrated
            commanded = step / DECISION_PERIOD
            behind = np.asarray(v)[None, :] - commanded  # (actions, 3)
            path = (here + _T[None, :, None] * step[:, None, :]
                    + _LAGGED[None, :, None] * behind[:, None, :])
            ends = commanded + _DECAY * behind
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
            after = None if ends is None else tuple(ends[action])
            heapq.heappush(frontier, (priority, steps + 1, tie, tuple(nxt), via, c, after))
            if priority < best[0]:
                best = (priority, via)
    if frontier:  # the budget ran out: the way to the most promising state so far
        return Verdict(index, "undecided", None, expanded, best[1])
    return Verdict(index, "unflyable", None, expanded)


class PlannerPilot:
    """A pilot that knows the layout: before each step it plans again (`plan`) from where
    `env`'s drone is and how fast it flies (the lagged model), for a wider body with a margin
    (`radius`, `margin`, `above`), and takes the first action of the path found. Where that
    careful plan finds none (the drone already too near something to keep the margin), it plans
    again for the body's inscribed radius with no margin, and takes that path's first action,
    or the first action towards the most promising state searched (the forward action where
    there is none). It flies the same `act` as the evaluator's policies
    (`evaluator.protocol.fly`) and the actors' demonstration flights (`actors.actor`)."""

    def __init__(self, env: QuadNavEnv, *, radius: float = FLY_RADIUS,
                 margin: float = FLY_MARGIN, above: float = FLY_ABOVE,
                 expansions: int = FLY_EXPANSIONS) -> None:
        self.env, self.expansions = env, expansions
        self.radius, self.margin, self.above = radius, margin, above

    def act(self, obs: np.ndarray, navigator_turn_deg: float, flight_state: np.ndarray,
            new_flight: bool) -> int:
        advice = self.advise()
        return FORWARD if advice is None else advice

    def advise(self) -> int | None:
        """The action this pilot would take where `env`'s drone is now (None: no plan for
        either body has a first action); the actors' labels (`expert_labels`)."""
        env = self.env
        where, left = tuple(env.state.position), env.max_steps - env.state.steps
        velocity = env.velocity()
        verdict = plan(env.scene, where, max_steps=left, expansions=self.expansions,
                       radius=self.radius, margin=self.margin, above=self.above,
                       velocity=velocity, turn_deg=env.turn_deg)
        if verdict.first_action is None:
            verdict = plan(env.scene, where, max_steps=left, expansions=self.expansions,
                           velocity=velocity, turn_deg=env.turn_deg)
        return verdict.first_action

    def close(self) -> None:
        pass
