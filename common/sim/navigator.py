"""The navigator: the turn that faces the goal (paper §III-A, §III-D).

The turn a step flies is the navigator's turn plus the DQN's turn (the action table is in
`common.spec`); the altitude is the DQN's alone.
"""

from __future__ import annotations

import math


def wrap_deg(angle: float) -> float:
    """Wrap an angle to [-180, 180) degrees."""
    return (angle + 180.0) % 360.0 - 180.0


def navigator_turn_deg(position: tuple[float, float, float], yaw: float,
                       goal: tuple[float, float, float]) -> float:
    """The turn (degrees, left positive) that faces the goal in the horizontal plane (§III-A).

    `yaw` is the current heading in radians (ENU, 0 = +x).
    """
    bearing = math.atan2(goal[1] - position[1], goal[0] - position[0])
    return wrap_deg(math.degrees(bearing - yaw))
