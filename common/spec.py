"""The facts every part of quadnav agrees on: observation, actions, step limit, camera modes.

The environment produces observations of this shape and takes these actions, the Q-network
has one output per action, the wire format checks frames and actions against them, and a
policy flown outside this code base needs all of them. They are defined here once, in plain
Python, so that importing them (the wire format does) imports neither the simulator nor torch.
`docs/design.md` §1 explains each value and where it comes from.

The action table (paper §III-C, §III-D; the turns and speeds are our choice):

| index | altitude | DQN turn  |   | index | altitude | DQN turn        |
|------:|----------|----------:|---|------:|----------|----------------:|
|     0 | up       |  left 15° |   |     7 | level    |       right 15° |
|     1 | up       |   left 5° |   |     8 | down     |        left 15° |
|     2 | up       |  right 5° |   |     9 | down     |         left 5° |
|     3 | up       | right 15° |   |    10 | down     |        right 5° |
|     4 | level    |  left 15° |   |    11 | down     |       right 15° |
|     5 | level    |   left 5° |   |    12 | level    | 0 (go forward)  |
|     6 | level    |  right 5° |   |       |          |                 |

A run may set a wider turn (`turn_deg`, `action_table`): its actions turn by it and a third
of it instead of 15° and 5°, the indices staying the same. Every action flies forward at
`FORWARD_SPEED` for `DECISION_PERIOD`; "up" and "down" add ±`VERTICAL_SPEED`. Left is a
positive (counter-clockwise) yaw in the ENU frame. The turn a step flies is the navigator's
turn (which faces the goal) plus the DQN's turn; the altitude is the DQN's alone (paper
§III-D).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from enum import IntEnum
from typing import Any

# --- observation (paper §III-B)

FRAME_SIZE = 80
"""Side of one depth frame, pixels (paper §III-B: 80x80)."""
FRAME_SHAPE = (FRAME_SIZE, FRAME_SIZE)
FRAME_BYTES = FRAME_SIZE * FRAME_SIZE
"""One frame as uint8: 80 rows of 80 pixels, row-major."""
STACK = 4
"""Frames in an observation, oldest first (paper §III-B: the last 4 depth images)."""
OBS_SHAPE = (STACK, *FRAME_SHAPE)
DEPTH_RANGE_M = 20.0
"""A frame's pixel p means a depth of p * DEPTH_RANGE_M / 255 metres along the optical axis,
255 meaning that far or farther (the camera's far plane; our choice)."""

FLIGHT_STATE = ("goal_height_m", "goal_distance_m", "ground_range_m")
"""What a drone knows of its flight besides the frames, in metres, after each step: the
goal's height above it (negative: the goal is below), its horizontal distance to the goal (the
navigator knows both: they are what its turn is computed from), and the range straight down to
whatever is below (an altimeter's; at most `GROUND_RANGE_M`). A network trained with
`flight_state` takes them beside the frames (our choice)."""
FLIGHT_STATE_SCALE_M = (8.0, 40.0, 8.0)
"""What the network divides each `FLIGHT_STATE` value by, so that they are about [-1, 1]: the
ceiling's height, the longest standard street, the ceiling's height."""
GROUND_RANGE_M = 8.0
"""The downward range's largest reading (the ceiling's height: nothing is farther below)."""

# --- actions (paper §III-C, §III-D)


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


TURN_DEG = 15.0
"""The DQN's wide turn (paper §III-C): its actions turn by ±`TURN_DEG` or a third of it (5°)."""
COLLISION_PENALTY = 50.0
"""What a collision costs in the reward (paper §III-E), unless a run's `collision_penalty` says
otherwise (`common.sim.env`)."""
MAX_TURN_DEG = 45.0
"""The widest turn a run may set (`check_turn`): half the default camera's field of view."""


@functools.lru_cache(maxsize=8)
def action_table(turn_deg: float = TURN_DEG) -> tuple[Action, ...]:
    """The 13 actions with the wide turn `turn_deg` (the paper's 15° by default) and the narrow
    one a third of it: altitude {up, level, down} x turn {left wide, left narrow, right narrow,
    right wide}, then forward. Only the turns' size changes with `turn_deg`, never an index."""
    turns = (turn_deg, turn_deg / 3, -turn_deg / 3, -turn_deg)
    return tuple(Action(alt, turn) for alt in (Altitude.UP, Altitude.LEVEL, Altitude.DOWN)
                 for turn in turns) + (Action(Altitude.LEVEL, 0.0),)


ACTIONS: tuple[Action, ...] = action_table()
"""The paper's table (the module's docstring)."""
NUM_ACTIONS = len(ACTIONS)
"""13: altitude {up, level, down} x turn {left 15°, left 5°, right 5°, right 15°}, + forward."""
MIRRORED = tuple(ACTIONS.index(Action(a.altitude, -a.turn_deg)) for a in ACTIONS)
"""`MIRRORED[a]`: action `a` in the street mirrored left to right (the turn's side swapped)."""
FORWARD = NUM_ACTIONS - 1
"""The 13th action: go forward, level, no DQN turn. Always taking it = the navigator alone."""
NO_ACTION = 255
"""An expert-action field with no action in it: a step the planner did not label."""

FORWARD_SPEED = 2.0
"""m/s along the commanded heading. Our choice."""
VERTICAL_SPEED = 1.0
"""m/s for "up" and "down". Our choice."""
DECISION_PERIOD = 0.5
"""Seconds of simulated flight per env step (one action). Our choice."""



@dataclass(frozen=True)
class Command:
    """What one action commands for one decision period, the navigator's turn included."""

    turn_deg: float
    """The heading change: the navigator's turn plus the DQN's (left positive)."""
    yaw_rate_deg_s: float
    """`turn_deg` spread over the decision period."""
    climb_m_s: float
    forward_m_s: float


def command(action: int, navigator_turn_deg: float, navigator_climb_m_s: float = 0.0,
            turn_deg: float = TURN_DEG) -> Command:
    """The final turn is the navigator's turn plus the DQN's (from `action_table(turn_deg)`);
    the altitude is the DQN's alone (paper §III-D), plus the navigator's climb when it has
    one."""
    a = action_table(turn_deg)[action]
    turn = navigator_turn_deg + a.turn_deg
    return Command(turn_deg=turn, yaw_rate_deg_s=turn / DECISION_PERIOD,
                   climb_m_s=VERTICAL_SPEED * int(a.altitude) + navigator_climb_m_s,
                   forward_m_s=FORWARD_SPEED)


def _is_number(x: object) -> bool:
    """An int or a float, not a bool."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check_turn(turn_deg: object) -> float:
    """`turn_deg` if it is a number in (0, `MAX_TURN_DEG`], else `ValueError`: a run's wide
    turn (`action_table`)."""
    if not _is_number(turn_deg) or not 0.0 < turn_deg <= MAX_TURN_DEG:
        raise ValueError(f"turn_deg must be a number in (0, {MAX_TURN_DEG:g}] degrees, "
                         f"not {turn_deg!r}")
    return float(turn_deg)


def check_navigator_climb(cap_m_s: object) -> float:
    """`cap_m_s` if it is a number in [0, `VERTICAL_SPEED`], else `ValueError`: the navigator
    climb's largest rate (0: none)."""
    if not _is_number(cap_m_s) or not 0.0 <= cap_m_s <= VERTICAL_SPEED:
        raise ValueError(f"navigator_climb must be a number in [0, {VERTICAL_SPEED:g}] m/s, "
                         f"not {cap_m_s!r}")
    return float(cap_m_s)


# --- episodes and camera

MAX_STEPS = 150
"""Episode step limit: a flight that has not ended by then is truncated. Our choice."""
GOAL_RADIUS = 2.0
"""Reaching within this 3-D distance of the goal ends the flight. Our choice."""
CAMERA_SIZE = (256, 144)
"""Width and height of the "default" camera's image: AirSim's depth image (paper §III-B)."""
HFOV_DEG = 90.0
"""The horizontal field of view of the "default" and "fast" cameras; the vertical one follows
from the 16:9 image. Our choice, as is the near plane."""
WIDE_HFOV_DEG = 120.0
"""The "wide" camera's horizontal field of view (88° vertical): a column 35-66° off the
heading, or a cube's back edge below the drone, stays in view. Our choice."""


@dataclass(frozen=True)
class CameraMode:
    """How a camera mode renders: its image in pixels, its horizontal field of view (every
    mode has the 16:9 projection of `CAMERA_SIZE`), and how an image larger than 80x80 is
    reduced to it: "area" averages (OpenCV's INTER_AREA); "min" keeps each block's nearest
    depth, so that an obstacle narrower than a frame pixel still shows in the frame."""

    image_px: tuple[int, int]
    hfov_deg: float
    reduce: str = "area"

    @property
    def vfov_deg(self) -> float:
        aspect = CAMERA_SIZE[0] / CAMERA_SIZE[1]
        return math.degrees(2 * math.atan(math.tan(math.radians(self.hfov_deg) / 2) / aspect))


CAMERAS: dict[str, CameraMode] = {
    "default": CameraMode(CAMERA_SIZE, HFOV_DEG),
    "fast": CameraMode(FRAME_SHAPE, HFOV_DEG),
    "wide": CameraMode(FRAME_SHAPE, WIDE_HFOV_DEG),
    "wide-min": CameraMode((3 * FRAME_SIZE, FRAME_SIZE), WIDE_HFOV_DEG, reduce="min"),
}
""""default" renders 256x144 like AirSim and resizes to 80x80 (the paper); "fast" renders
80x80 directly with the same projection (our choice, about 4x cheaper); "wide" renders 80x80
directly with a 120° field of view (our choice); "wide-min" renders the wide view 240x80 and
keeps the nearest depth of each 3 pixels side by side (our choice): at 1.5° a frame pixel,
the renderer, which samples each pixel's centre, misses a column of 0.1 m radius 10 m away
in about half of the frames; rendered 3x finer across and min-reduced, it shows in all of them.
Columns stand upright, so only the width is refined (about a third of 240x240's render time)."""
CAMERA_MODES = tuple(CAMERAS)
DEFAULT_CAMERA = "default"
NEAR_M = 0.1


def check_camera(mode: object) -> str:
    """`mode` if it is one of `CAMERA_MODES`, else `ValueError` saying which are."""
    if mode not in CAMERA_MODES:
        raise ValueError(f"camera mode must be one of {', '.join(CAMERA_MODES)}, not {mode!r}")
    return mode  # type: ignore[return-value]


WEIGHT_INITS = ("torch", "orthogonal")
"""How the networks' first weights can be drawn (`common.network.initialise`)."""


def check_weight_init(scheme: object) -> str:
    """`scheme` if it is one of `WEIGHT_INITS`, else `ValueError` saying which are."""
    if scheme not in WEIGHT_INITS:
        raise ValueError(f"weight_init must be one of {', '.join(WEIGHT_INITS)}, not {scheme!r}")
    return scheme  # type: ignore[return-value]


def check_sensor(depth_noise: object, dropout: object) -> None:
    """`ValueError` unless `depth_noise` >= 0 and 0 <= `dropout` < 1: the depth camera's
    optional noise (relative standard deviation) and pixel dropout (`common.sim.camera`)."""
    for name, value, top in (("depth_noise", depth_noise, math.inf), ("dropout", dropout, 1.0)):
        if not _is_number(value) or not 0.0 <= value < top:
            raise ValueError(f"{name} must be a number in [0, {top:g}), not {value!r}")


def check_collision_penalty(penalty: object) -> float:
    """`penalty` as a float, or `ValueError` unless it is a finite number > 0: the reward a
    collision costs on top of the step's progress (`common.sim.env`; 50 in the paper)."""
    if not _is_number(penalty) or not 0.0 < penalty < math.inf:
        raise ValueError(f"collision_penalty must be a finite number in (0, inf), not {penalty!r}")
    return float(penalty)


def check_clearance(penalty: object, margin: object) -> None:
    """`ValueError` unless `penalty` >= 0 and `margin` > 0: the environment's clearance
    shaping (reward per metre nearer than `margin` metres to a solid; `common.sim.env`)."""
    if not _is_number(penalty) or not 0.0 <= penalty < math.inf:
        raise ValueError(f"clearance_penalty must be a finite number in [0, inf), not {penalty!r}")
    if not _is_number(margin) or not 0.0 < margin < math.inf:
        raise ValueError(f"clearance_margin must be a finite number in (0, inf), not {margin!r}")


@dataclass(frozen=True)
class PolicyEnv:
    """The env settings a policy flies in: those it was trained in (a checkpoint's config
    carries them), since its network expects that camera, that step limit, that navigator
    and those turns. Carried as one from the checkpoint to the policy card, the evaluator's
    flights and their report; `ValueError` for a value the env would refuse."""

    camera: str = DEFAULT_CAMERA
    max_steps: int = MAX_STEPS
    navigator_climb: float = 0.0
    """The navigator's climb towards the goal's altitude, m/s at most (0: the DQN's alone)."""
    turn_deg: float = TURN_DEG
    """The actions' wide turn (`action_table`)."""

    def __post_init__(self) -> None:
        check_camera(self.camera)
        if (isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int)
                or self.max_steps < 1):
            raise ValueError(f"max_steps must be an int >= 1, not {self.max_steps!r}")
        object.__setattr__(self, "navigator_climb", check_navigator_climb(self.navigator_climb))
        object.__setattr__(self, "turn_deg", check_turn(self.turn_deg))

    @classmethod
    def of(cls, config: Any) -> PolicyEnv:
        """Those of a `TrainConfig` as a dict (a checkpoint's `config`); the defaults where
        a key is absent, as in checkpoints from before it (and baselines, which have none)."""
        config = config if isinstance(config, dict) else {}
        return cls(**{f: config[f] for f in POLICY_ENV_KEYS if f in config})


POLICY_ENV_KEYS = tuple(f.name for f in fields(PolicyEnv))
"""`PolicyEnv`'s fields: the names a `TrainConfig`, the env and a report give them too."""


_TO_FRAME = {"area": "area-average resize (OpenCV INTER_AREA)",
             "min": "each block's nearest depth (the minimum over blocks of image_px / 80 "
                    "pixels), before quantisation"}


def policy_card(env: PolicyEnv, flight_state: bool = False) -> dict[str, Any]:
    """How to fly a policy trained in `env`, with (or without) the flight state, outside this
    code base: what its network takes and gives, what each action commands, how the
    navigator's turn (and climb) joins in. The JSON sidecar of an exported network, and what
    `quadnav serve` tells its clients."""
    camera, navigator_climb, turn_deg = env.camera, env.navigator_climb, env.turn_deg
    mode = CAMERAS[camera]
    return {
        "format": 1,
        "input": {"name": "obs", "dtype": "uint8", "shape": ["batch", STACK, *FRAME_SHAPE],
                  "frames": "the last 4 depth frames, oldest first; at the start of a flight "
                            "its first frame 4 times",
                  "pixel": f"depth along the camera axis: p * {DEPTH_RANGE_M:g} / 255 m "
                           f"(255: {DEPTH_RANGE_M:g} m or farther)"},
        "flight_state": None if not flight_state else {
            "name": "flight_state", "dtype": "float32", "shape": ["batch", len(FLIGHT_STATE)],
            "values": list(FLIGHT_STATE),
            "meaning": "after the observation's newest frame: the goal's height minus the "
                       "drone's (m), the horizontal distance to the goal (m), and the range "
                       f"straight down to whatever is below (m, at most {GROUND_RANGE_M:g})"},
        "output": {"name": "q_values", "dtype": "float32", "shape": ["batch", NUM_ACTIONS],
                   "action": "the argmax"},
        "camera": {"mode": camera, "image_px": list(mode.image_px), "hfov_deg": mode.hfov_deg,
                   "aspect": CAMERA_SIZE[0] / CAMERA_SIZE[1], "near_m": NEAR_M,
                   "far_m": DEPTH_RANGE_M, "to_80x80": _TO_FRAME[mode.reduce]
                   if mode.image_px != FRAME_SHAPE else "rendered at 80x80"},
        "actions": [{"index": i, "name": a.name, "altitude": a.altitude.name.lower(),
                     "climb_m_s": VERTICAL_SPEED * int(a.altitude), "turn_deg": a.turn_deg}
                    for i, a in enumerate(action_table(turn_deg))],
        "forward_m_s": FORWARD_SPEED,
        "decision_period_s": DECISION_PERIOD,
        "navigator": "each step turns by navigator_turn_deg + the action's turn_deg, where "
                     "navigator_turn_deg (left positive) would face the goal in the horizontal "
                     "plane; " + ("the altitude follows the action alone" if not navigator_climb
                                  else "each step climbs at the action's climb_m_s + "
                                  "clip((goal_z - z) / max(d / forward_m_s, "
                                  "decision_period_s), -navigator_climb_m_s, "
                                  "navigator_climb_m_s) m/s, d being the horizontal "
                                  "distance to the goal"),
        "navigator_climb_m_s": navigator_climb,
        "turn_deg": turn_deg,
        "max_steps": env.max_steps,
        "goal_radius_m": GOAL_RADIUS,
    }
