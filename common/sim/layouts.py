"""Procedural street layouts: a pure function of (split, seed), through the place id.

The standard generator (the train and test splits) and the hard one (`train-hard`,
`test-hard`) share the street, the houses and the obstacle shapes; `common.sim.scene` says
what a scene is and why the splits are disjoint. The hard generator keeps a feature only if a
corridor at least `MIN_GAP` wide still runs from the start to the goal (`_Corridor`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.sim.scene import (
    START_Y_STD,
    START_Z,
    House,
    Obstacle,
    Scene,
    Start,
    check_split,
    is_hard,
)

_PARITY = {"train": 0, "test": 1, "train-hard": 0, "test-hard": 1}
"""Train splits use even place ids, test splits odd ones."""


def place_id(split: str, seed: int) -> int:
    """The place a split's seed maps to: even ids for train, odd ids for test (disjoint). A
    hard split's place ids are the same numbers in the hard family of layouts."""
    return 2 * int(seed) + _PARITY[check_split(split)]


def generate(split: str, seed: int) -> Scene:
    """The procedural street layout of (`split`, `seed`), start position included."""
    pid = place_id(split, seed)
    if is_hard(split):
        return _generate_hard(pid, name=f"{split}-{seed}")
    rng = np.random.default_rng([0x51AD, pid])
    half, start, goal = _street(rng, (10.0, 13.0), (30.0, 40.0))
    return Scene(goal=goal, start=start, houses=_houses(rng, half, goal[0] + 15.0),
                 obstacles=_obstacles(rng, (0.0, start.y_mean), goal, half),
                 street_width=2 * half, name=f"{split}-{seed}")


def _street(rng: np.random.Generator, half_width: tuple[float, float],
            goal_x: tuple[float, float]) -> tuple[float, Start, tuple[float, float, float]]:
    """(half-width, start, goal) of a street: the start at x = 0 and at least 3 m from the
    street's edges, the goal at most 4 m to either side."""
    half = float(rng.uniform(*half_width))
    y_limit = half - 3.0
    start_y = float(np.clip(rng.normal(0.0, START_Y_STD), -y_limit, y_limit))
    goal = (float(rng.uniform(*goal_x)), float(rng.uniform(-4.0, 4.0)), START_Z)
    return half, Start(x=0.0, y_mean=start_y, y_std=0.0, y_limit=y_limit, z=START_Z), goal


def _houses(rng: np.random.Generator, half: float, x_end: float) -> tuple[House, ...]:
    houses = []
    for side in (1.0, -1.0):
        x = -12.0
        while x < x_end:
            width, depth = rng.uniform(6.0, 12.0), rng.uniform(6.0, 10.0)
            front = half + rng.uniform(0.0, 1.5)
            houses.append(House(center=(x + width / 2, side * (front + depth / 2)),
                                size=(width, depth, rng.uniform(4.0, 12.0))))
            x += width + rng.uniform(1.0, 4.0)
    return tuple(House(tuple(map(float, h.center)), tuple(map(float, h.size))) for h in houses)


def _obstacles(rng: np.random.Generator, start: tuple[float, float],
               goal: tuple[float, float, float], half: float) -> tuple[Obstacle, ...]:
    """1-3 obstacles between start and goal, the first on the straight line (otherwise the
    navigator alone would succeed)."""
    line = _Line(start, goal)
    placed: list[tuple[float, Obstacle]] = []
    for i in range(int(rng.integers(1, 4))):
        kind = str(rng.choice(["cube", "column", "wall"]))
        t = rng.uniform(0.35, 0.7) if i == 0 else rng.uniform(0.2, 0.85)
        if any(abs(t - u) * line.length < 6.0 for u, _ in placed):
            continue  # keep room to manoeuvre between obstacles
        offset = rng.uniform(-0.3, 0.3) if i == 0 else rng.uniform(-half + 2.0, half - 2.0)
        cx, cy = line.at(t, offset)
        center = (float(cx), float(np.clip(cy, -half + 1.0, half - 1.0)))
        if kind == "cube":  # on the line it must reach the flight altitude (2 m)
            obs = _cube(rng, center, (2.5, 3.0) if i == 0 else (1.0, 3.0))
        elif kind == "column":
            obs = _column(rng, center, (0.25, 0.6))
        else:  # spans much of the street, leaves >= 3 m below the ceiling to fly over
            obs = _wall(rng, center, (0.4, 0.7), 2 * half, line.heading_deg, (-20.0, 20.0))
        placed.append((t, obs))
    return tuple(o for _, o in placed)


@dataclass(frozen=True)
class _Line:
    """The straight start->goal line on the ground."""

    start: tuple[float, float]
    goal: tuple[float, ...]

    @property
    def dx(self) -> float:
        return self.goal[0] - self.start[0]

    @property
    def dy(self) -> float:
        return self.goal[1] - self.start[1]

    @property
    def length(self) -> float:
        return math.hypot(self.dx, self.dy)

    @property
    def heading_deg(self) -> float:
        return math.degrees(math.atan2(self.dy, self.dx))

    def at(self, t: float, offset: float = 0.0) -> tuple[float, float]:
        """The point a fraction `t` of the way along, `offset` metres to its left."""
        ux, uy = self.dx / self.length, self.dy / self.length
        return self.start[0] + t * self.dx - offset * uy, self.start[1] + t * self.dy + offset * ux


def _cube(rng: np.random.Generator, center: tuple[float, float],
          side: tuple[float, float]) -> Obstacle:
    return Obstacle("cube", center, size=float(rng.uniform(*side)),
                    yaw_deg=float(rng.uniform(0, 90)))


def _column(rng: np.random.Generator, center: tuple[float, float],
            radius: tuple[float, float]) -> Obstacle:
    return Obstacle("column", center, radius=float(rng.uniform(*radius)))


def _wall(rng: np.random.Generator, center: tuple[float, float], span: tuple[float, float],
          width: float, heading_deg: float, turn_deg: tuple[float, float]) -> Obstacle:
    """A wall 3-5 m high (>= 3 m below the ceiling to fly over) whose length is a fraction
    `span` of `width`, turned by `turn_deg` from square across `heading_deg`."""
    return Obstacle("wall", center, length=float(rng.uniform(*span) * width),
                    height=float(rng.uniform(3.0, 5.0)), thickness=float(rng.uniform(0.3, 0.5)),
                    yaw_deg=float(heading_deg + rng.uniform(*turn_deg)))


MIN_GAP = 3.0
"""The narrowest way through a standard layout, metres: a wall spans at most 70 % of a street
at least 20 m wide, so it leaves 3 m or more beside it. Every hard layout keeps a corridor
this wide from the start to the goal (`_Corridor`)."""
_CELL = 0.2
"""Grid step of the corridor check, metres."""
_MARGIN = 0.15
"""Added to the corridor's half-width: a straight hop between two grid points clear by this
much more than half the gap is itself clear (a distance is 1-Lipschitz, hops <= 0.29 m)."""
_APART = 0.5
"""Obstacles of a hard layout keep at least this far apart (they stay distinct)."""


def _generate_hard(pid: int, name: str) -> Scene:
    """The hard layout of place `pid`: its own random stream, so never a standard layout."""
    rng = np.random.default_rng([0x4A2D, pid])
    half, start, goal = _street(rng, (7.0, 10.0), (40.0, 60.0))
    return Scene(goal=goal, start=start, houses=_houses(rng, half, goal[0] + 15.0),
                 obstacles=_hard_obstacles(rng, _Line((0.0, start.y_mean), goal), half),
                 street_width=2 * half, name=name)


_Feature = Callable[[np.random.Generator, _Line, float, int], tuple[Obstacle, ...]]
"""(rng, line, half-width, room) -> some obstacles, at most `room` of them (maybe none)."""


def _hard_obstacles(rng: np.random.Generator, line: _Line, half: float) -> tuple[Obstacle, ...]:
    """4-8 obstacles: one next to the start, one next to the goal, a row or a field of thin
    columns, then steep walls, rows, fields, cubes and columns until the count is reached.
    A drawn feature is kept only if the layout stays flyable (`_Corridor`) and it keeps
    `_APART` from what is placed; otherwise it is drawn again, a bounded number of times."""
    count = int(rng.integers(4, 9))
    corridor = _Corridor(line, half)
    placed: list[Obstacle] = []
    plan: list[_Feature] = [_near_start, _near_goal, _column_group]
    for draw in (*plan, *[_any_feature] * 24):
        if len(placed) >= count:
            break
        for _ in range(16):
            feature = draw(rng, line, half, count - len(placed))
            if feature and corridor.add(feature):
                placed.extend(feature)
                break
    return tuple(placed)


def _near_start(rng: np.random.Generator, line: _Line, half: float,
                room: int) -> tuple[Obstacle, ...]:
    """A cube or a column 4-7 m ahead of the start, within 1.5 m of the line."""
    center = line.at(rng.uniform(4.0, 7.0) / line.length, rng.uniform(-1.5, 1.5))
    if rng.random() < 0.5:
        return _in_street(half, [_cube(rng, center, (1.0, 2.5))])
    return _in_street(half, [_column(rng, center, (0.1, 0.4))])


def _near_goal(rng: np.random.Generator, line: _Line, half: float,
               room: int) -> tuple[Obstacle, ...]:
    """A cube or a column 3-6 m before the goal, within 1.5 m of the line."""
    center = line.at(1.0 - rng.uniform(3.0, 6.0) / line.length, rng.uniform(-1.5, 1.5))
    if rng.random() < 0.5:
        return _in_street(half, [_cube(rng, center, (1.0, 2.5))])
    return _in_street(half, [_column(rng, center, (0.25, 0.6))])


def _column_group(rng: np.random.Generator, line: _Line, half: float,
                  room: int) -> tuple[Obstacle, ...]:
    """A slalom row or a field of thin columns, whichever fits in `room` (a field needs 4)."""
    if room >= 4 and rng.random() < 0.5:
        return _column_field(rng, line, half, room)
    return _slalom(rng, line, half, room)


def _slalom(rng: np.random.Generator, line: _Line, half: float,
            room: int) -> tuple[Obstacle, ...]:
    """2-5 thin columns in series along the line, 3-5 m apart, on alternate sides of it."""
    n = min(room, int(rng.integers(2, 6)))
    if n < 2:
        return ()
    step, swing = rng.uniform(3.0, 5.0), rng.uniform(0.6, 1.5)
    offset, side = rng.uniform(-2.0, 2.0), rng.choice([-1.0, 1.0])
    first = rng.uniform(8.0, line.length - 8.0 - (n - 1) * step)
    return _in_street(half, [
        _column(rng, line.at((first + k * step) / line.length,
                             offset + side * swing * (-1) ** k), (0.1, 0.25))
        for k in range(n)])


def _column_field(rng: np.random.Generator, line: _Line, half: float,
                  room: int) -> tuple[Obstacle, ...]:
    """A grid of 2x2 to 3x3 thin columns, 3-5 m apart, each jittered by up to 0.4 m."""
    shapes = [(a, b) for a in (2, 3) for b in (2, 3) if a * b <= room]
    if not shapes:
        return ()
    rows, cols = shapes[int(rng.integers(len(shapes)))]
    along, across = rng.uniform(3.0, 5.0), rng.uniform(3.0, 5.0)
    middle = rng.uniform(12.0, line.length - 12.0)
    offset = rng.uniform(-half / 2, half / 2)
    columns = []
    for i in range(rows):
        for j in range(cols):
            s = middle + (i - (rows - 1) / 2) * along + rng.uniform(-0.4, 0.4)
            o = offset + (j - (cols - 1) / 2) * across + rng.uniform(-0.4, 0.4)
            columns.append(_column(rng, line.at(s / line.length, o), (0.1, 0.25)))
    return _in_street(half, columns)


def _steep_wall(rng: np.random.Generator, line: _Line, half: float,
                room: int) -> tuple[Obstacle, ...]:
    """A wall turned 35-60 deg from square across the street, 50-90 % of its width long."""
    center = line.at(rng.uniform(0.25, 0.75), rng.uniform(-half / 2, half / 2))
    turn = (35.0, 60.0) if rng.random() < 0.5 else (-60.0, -35.0)
    return _in_street(half, [_wall(rng, center, (0.5, 0.9), 2 * half, line.heading_deg, turn)])


def _anywhere(rng: np.random.Generator, line: _Line, half: float,
              room: int) -> tuple[Obstacle, ...]:
    """A cube (1-3 m) or a column (radius 0.25-0.6 m) anywhere between start and goal."""
    center = line.at(rng.uniform(0.15, 0.85), rng.uniform(-half + 1.5, half - 1.5))
    if rng.random() < 0.5:
        return _in_street(half, [_cube(rng, center, (1.0, 3.0))])
    return _in_street(half, [_column(rng, center, (0.25, 0.6))])


def _any_feature(rng: np.random.Generator, line: _Line, half: float,
                 room: int) -> tuple[Obstacle, ...]:
    draw = (_steep_wall, _column_group, _anywhere)[int(rng.integers(3))]
    return draw(rng, line, half, room)


def _in_street(half: float, obstacles: list[Obstacle]) -> tuple[Obstacle, ...]:
    """`obstacles`, or none if a centre lies within 1 m of the street's edges."""
    if any(abs(o.center[1]) > half - 1.0 for o in obstacles):
        return ()
    return tuple(Obstacle(o.kind, (float(o.center[0]), float(o.center[1])), o.size, o.radius,
                          o.length, o.height, o.thickness, o.yaw_deg) for o in obstacles)


class _Corridor:
    """Is the street still flyable? A grid over the street from the start to the goal keeps
    each point's distance to the nearest obstacle's footprint (every obstacle counts as
    reaching the ceiling: flying over is never needed). Flyable means: a corridor `MIN_GAP`
    wide (plus `_MARGIN`) runs from the start to the goal, inside the street, never turning
    back and never more than 45 deg off the street's axis. Start and goal are then clear of
    every obstacle by at least `MIN_GAP` / 2, and every cross-section of the street between
    them has a gap at least `MIN_GAP` wide."""

    def __init__(self, line: _Line, half: float) -> None:
        (x0, y0), (x1, y1) = line.start, line.goal[:2]
        steps = max(1, math.ceil((x1 - x0) / _CELL))
        self.step = (x1 - x0) / steps  # <= _CELL; the same across, so a diagonal is 45 deg
        self.clear = _MARGIN + MIN_GAP / 2
        below, above = math.floor((y0 + half) / self.step), math.floor((half - y0) / self.step)
        self.xs = x0 + self.step * np.arange(steps + 1)
        self.ys = y0 + self.step * np.arange(-below, above + 1)  # the street, edge to edge
        self.inside = np.abs(self.ys) <= half - self.clear  # where the corridor's axis may run
        self.start_row = below
        self.goal = (x1, y1)
        self.goal_row = int(round((y1 - y0) / self.step)) + below
        self.grid = np.meshgrid(self.xs, self.ys, indexing="ij")
        self.distance = np.full(self.grid[0].shape, np.inf)

    def add(self, obstacles: tuple[Obstacle, ...]) -> bool:
        """Add `obstacles` if the street stays flyable and they keep `_APART` from those
        already added; whether they were added."""
        new = np.minimum.reduce([_footprint_distance(o, *self.grid) for o in obstacles])
        if np.any((new <= 0.0) & (self.distance < _APART)):
            return False
        distance = np.minimum(self.distance, new)
        if not self._flyable(distance) or any(
                _footprint_distance(o, np.asarray(self.goal[0]), np.asarray(self.goal[1]))
                < self.clear for o in obstacles):
            return False
        self.distance = distance
        return True

    def _flyable(self, distance: np.ndarray) -> bool:
        if not 0 <= self.goal_row < distance.shape[1]:
            return False
        free = (distance >= self.clear) & self.inside
        bits = [int.from_bytes(np.packbits(row, bitorder="little").tobytes(), "little")
                for row in free]
        reach = bits[0] & (1 << self.start_row)
        for column in bits[1:]:
            reach = (reach | reach << 1 | reach >> 1) & column
            if not reach:
                return False
        return bool(reach >> self.goal_row & 1)


def _footprint_distance(o: Obstacle, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance on the ground from (x, y) to obstacle `o`'s footprint (0 inside)."""
    dx, dy = x - o.center[0], y - o.center[1]
    if o.kind == "column":
        return np.maximum(np.hypot(dx, dy) - o.radius, 0.0)
    hx, hy = (o.size / 2, o.size / 2) if o.kind == "cube" else (o.thickness / 2, o.length / 2)
    c, s = math.cos(math.radians(o.yaw_deg)), math.sin(math.radians(o.yaw_deg))
    along, across = c * dx + s * dy, -s * dx + c * dy
    return np.hypot(np.maximum(np.abs(along) - hx, 0.0), np.maximum(np.abs(across) - hy, 0.0))
