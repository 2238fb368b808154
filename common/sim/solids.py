"""A scene's solids as arrays, for the distance from a point to the nearest one.

The planner of `evaluator.oracle` searches with it, and the environment's clearance shaping
(`QuadNavEnv(clearance_penalty=...)`, docs/design.md §1.6) measures each step with it. The
drone is taken as a disc (`radius`) of the body's height: columns reach the ceiling, and a box
(a cube, a wall, a house) counts only where the body is not above its top.
"""

from __future__ import annotations

import math

import numpy as np

from common.sim.scene import Scene

RADIUS = 0.25
"""The ideal drone's radius, m: the inscribed circle of the 0.5 m body."""
HALF_HEIGHT = 0.06
"""Half the body's height, m."""


class Solids:
    """A scene's solids as arrays: columns (full height) and boxes (cubes, walls, houses).
    The drone is a disc of `radius`; `above` is how far above a box's top its body must stay
    to be clear of it (0: just above)."""

    def __init__(self, scene: Scene, radius: float = RADIUS, above: float = 0.0) -> None:
        self.radius, self.above = radius, above
        cols = [o for o in scene.obstacles if o.kind == "column"]
        self.columns = np.array([(*o.center, o.radius) for o in cols]).reshape(-1, 3)
        boxes = []
        for o in scene.obstacles:
            yaw = math.radians(o.yaw_deg)
            if o.kind == "cube":
                boxes.append((*o.center, o.size / 2, o.size / 2, yaw, o.size))
            elif o.kind == "wall":  # `length` runs across the heading `yaw_deg`
                boxes.append((*o.center, o.thickness / 2, o.length / 2, yaw, o.height))
        for h in scene.houses:
            boxes.append((*h.center, h.size[0] / 2, h.size[1] / 2, 0.0, h.size[2]))
        b = np.array(boxes).reshape(-1, 6)
        self.box_center, self.box_half = b[:, 0:2], b[:, 2:4]
        self.box_cos, self.box_sin, self.box_top = np.cos(b[:, 4]), np.sin(b[:, 4]), b[:, 5]
        self.ceiling = scene.ceiling

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """For points (..., 3): the horizontal distance to the nearest solid at the body's
        height (a box counts where the body is not above its top), m; inf where none is."""
        x, y, z = points[..., 0, None], points[..., 1, None], points[..., 2, None]
        out = np.full(points.shape[:-1], np.inf)
        if len(self.columns):
            d = np.hypot(x - self.columns[:, 0], y - self.columns[:, 1]) - self.columns[:, 2]
            out = np.minimum(out, d.min(-1))
        if len(self.box_top):
            dx, dy = x - self.box_center[:, 0], y - self.box_center[:, 1]
            along = self.box_cos * dx + self.box_sin * dy
            across = -self.box_sin * dx + self.box_cos * dy
            gap = np.hypot(np.maximum(np.abs(along) - self.box_half[:, 0], 0.0),
                           np.maximum(np.abs(across) - self.box_half[:, 1], 0.0))
            under = z - HALF_HEIGHT < self.box_top + self.above
            out = np.minimum(out, np.where(under, gap, np.inf).min(-1))
        return out

    def hit(self, points: np.ndarray, clearance: np.ndarray | None = None) -> np.ndarray:
        """For points (..., 3): whether the ideal drone there touches anything (`clearance`:
        the points' `clearance`, where the caller has it already)."""
        z = points[..., 2]
        if clearance is None:
            clearance = self.clearance(points)
        return (z < HALF_HEIGHT) | (z > self.ceiling - HALF_HEIGHT) | (clearance < self.radius)
