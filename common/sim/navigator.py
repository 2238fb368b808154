"""The navigator: the turn that faces the goal (paper §III-A, §III-D), and optionally the
glide down (or up) to the goal's altitude.

The turn a step flies is the navigator's turn plus the DQN's turn (the action table is in
`common.spec`); the altitude is the DQN's alone (the paper), or, with a navigator climb, the
DQN's climb plus the navigator's (`navigator_climb_m_s`).
"""

from __future__ import annotations

import math

from common.spec import DECISION_PERIOD, FORWARD_SPEED


def wrap_deg(angle: float) -> float:
    """Wrap an angle to [-180, 180) degrees."""
    return (angle + 180.0) % 360.0 - 180.0


def navigator_climb_m_s(position: tuple[float, float, float],
                        goal: tuple[float, float, float], cap_m_s: float) -> float:
    """The climb (m/s, up positive) of a glide to the goal: the height still to go, spread
    over the time still to fly to it horizontally at `FORWARD_SPEED` (at least one decision
    period), at most `cap_m_s` either way (0: none, the paper).

    Far from the goal the pull is gentle (3 m over 30 m: 0.2 m/s), so the DQN's climbs over
    obstacles are left alone; over the goal it is the cap, so the drone comes down to it."""
    horizontal = math.hypot(goal[0] - position[0], goal[1] - position[1])
    seconds = max(horizontal / FORWARD_SPEED, DECISION_PERIOD)
    return max(-cap_m_s, min(cap_m_s, (goal[2] - position[2]) / seconds))


def navigator_turn_deg(position: tuple[float, float, float], yaw: float,
                       goal: tuple[float, float, float]) -> float:
    """The turn (degrees, left positive) that faces the goal in the horizontal plane (§III-A).

    `yaw` is the current heading in radians (ENU, 0 = +x).
    """
    bearing = math.atan2(goal[1] - position[1], goal[0] - position[0])
    return wrap_deg(math.degrees(bearing - yaw))
