"""The 13-action table and the navigator (paper §III-A, §III-C, §III-D; SPEC §1).

| index | altitude | DQN turn |      | index | altitude | DQN turn |
|------:|----------|---------:|------|------:|----------|---------:|
|     0 | up       |  left 15° |      |     6 | level    |  right 5° |
|     1 | up       |   left 5° |      |     7 | level    | right 15° |
|     2 | up       |  right 5° |      |     8 | down     |  left 15° |
|     3 | up       | right 15° |      |     9 | down     |   left 5° |
|     4 | level    |  left 15° |      |    10 | down     |  right 5° |
|     5 | level    |   left 5° |      |    11 | down     | right 15° |
|       |          |          |      |    12 | level    |  0 (go forward) |

Every action flies forward at `FORWARD_SPEED`; "up"/"down" add ±`VERTICAL_SPEED`. Left is a
positive (counter-clockwise) yaw in PyBullet's ENU frame. The final turn of a step is the
navigator's turn (which faces the goal) plus the DQN's turn; altitude is the DQN's alone
(paper §III-D).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum


class Altitude(IntEnum):
    UP = 1
    LEVEL = 0
    DOWN = -1


@dataclass(frozen=True)
class Action:
    altitude: Altitude
    turn_deg: float
    """The DQN's turn; positive is left (counter-clockwise seen from above)."""

    @property
    def name(self) -> str:
        if self.turn_deg == 0:
            return "forward"
        side = "left" if self.turn_deg > 0 else "right"
        return f"{self.altitude.name.lower()}-{side}{abs(self.turn_deg):g}"


FORWARD_SPEED = 2.0
"""m/s along the commanded heading. Our choice (SPEC §1)."""
VERTICAL_SPEED = 1.0
"""m/s for "up" and "down". Our choice (SPEC §1)."""
DECISION_PERIOD = 0.5
"""Seconds of simulated flight per env step. Our choice (SPEC §1)."""

_TURNS = (15.0, 5.0, -5.0, -15.0)
ACTIONS: tuple[Action, ...] = tuple(
    Action(alt, turn) for alt in (Altitude.UP, Altitude.LEVEL, Altitude.DOWN) for turn in _TURNS
) + (Action(Altitude.LEVEL, 0.0),)
NUM_ACTIONS = len(ACTIONS)
FORWARD = NUM_ACTIONS - 1
"""The 13th action: go forward, level, no DQN turn. Always taking it = the navigator alone."""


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
