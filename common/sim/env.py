"""`QuadNav-v0`: the paper's quadcopter street task rebuilt in PyBullet (docs/design.md §1).

The step is a template (as gym-pybullet-drones' `BaseAviary`): `_command` turns the
action into setpoints (navigator turn + DQN turn, DQN altitude), `_fly` runs the physics,
then `_observe`, `_reward`, `_terminated`, `_truncated` and `_info`. A crash is `terminated`,
the step limit is `truncated` (the learner bootstraps through truncation).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p

from common.sim import quadcopter as quad
from common.sim.camera import DepthCamera, corrupt, quantise
from common.sim.layouts import generate
from common.sim.navigator import navigator_climb_m_s, navigator_turn_deg
from common.sim.scene import Obstacle, Scene, check_split, load_scene
from common.sim.solids import Solids
from common.spec import (
    COLLISION_PENALTY,
    DECISION_PERIOD,
    DEFAULT_CAMERA,
    GOAL_RADIUS,
    GROUND_RANGE_M,
    MAX_STEPS,
    NUM_ACTIONS,
    OBS_SHAPE,
    STACK,
    TURN_DEG,
    PolicyEnv,
    check_clearance,
    check_collision_penalty,
    check_navigator_climb,
    check_sensor,
    check_turn,
    command,
)

SUBSTEPS = round(DECISION_PERIOD * quad.PHYSICS_HZ)
CONTROL_EVERY = quad.PHYSICS_HZ // quad.CONTROL_HZ
CAMERA_OFFSET = quad.SPAN / 2 + 0.05
"""Metres ahead of the body centre, so the camera never sees the drone itself."""


@dataclass
class FlightState:
    """What the template hooks share during one step."""

    position: tuple[float, float, float]
    yaw: float
    distance: float
    navigator_turn_deg: float = 0.0
    collided: bool = False
    hit: str | None = None
    """What the collision touched: an obstacle's kind, "house", "ground" or "ceiling"."""
    steps: int = 0


class QuadNavEnv(gym.Env):
    """Fly from the start to the goal down a street, around obstacles, from depth images.

    `split` picks the procedural places (`train` or `test`, disjoint; `train-hard` or `test-hard`
    for the hard layouts); `scene` (a path or a `Scene`) flies one fixed layout instead.
    `camera="fast"` renders 80x80 directly, `camera="wide"` with a 120° field of view,
    `camera="wide-min"` that view min-reduced from 240x80. `depth_noise` (relative standard
    deviation, e.g. 0.02 for 2 % of the depth) and `dropout` (chance a pixel has no return and reads
    255, far) make the frames a real depth camera's (`camera.corrupt`); both are off by default, and
    their draws come from a generator spawned from the env's RNG at a seeded reset, so a seeded run
    is reproducible and the layouts and starts stay those without them.
    `navigator_climb` (m/s, 0: off, the paper) adds the navigator's glide to the goal's
    altitude, at most that fast, to the action's climb (`navigator.navigator_climb_m_s`).
    `turn_deg` is the DQN's wide turn (`common.spec.action_table`: 15°, the paper's, by
    default; the narrow turn is a third of it).
    `clearance_penalty` (0: off, the paper) takes that much reward per metre that a step ends
    nearer than `clearance_margin` metres to a solid (horizontally, at the body's height;
    `solids.Solids`), so that passes close by cost something before they end in a collision.
    `collision_penalty` is what a collision costs (the paper's 50 by default).
    `reset(options={"split": NAME})` changes the split from that flight on.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / DECISION_PERIOD)}

    def __init__(self, split: str = "train", scene: str | Path | Scene | None = None,
                 camera: str = DEFAULT_CAMERA, max_steps: int = MAX_STEPS,
                 render_mode: str | None = None, depth_noise: float = 0.0,
                 dropout: float = 0.0, navigator_climb: float = 0.0,
                 clearance_penalty: float = 0.0, clearance_margin: float = 1.0,
                 turn_deg: float = TURN_DEG,
                 collision_penalty: float = COLLISION_PENALTY) -> None:
        check_split(split)
        self.turn_deg = check_turn(turn_deg)
        check_sensor(depth_noise, dropout)
        check_clearance(clearance_penalty, clearance_margin)
        self.clearance_penalty = float(clearance_penalty)
        self.clearance_margin = float(clearance_margin)
        self.collision_penalty = check_collision_penalty(collision_penalty)
        self._solids: Solids | None = None
        self.navigator_climb = check_navigator_climb(navigator_climb)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self.split = split
        self.fixed_scene = load_scene(scene) if isinstance(scene, (str, Path)) else scene
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.depth_noise, self.dropout = float(depth_noise), float(dropout)
        self._sensor_rng: np.random.Generator | None = None
        self.observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, np.uint8)
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self.client = p.connect(p.DIRECT)
        self.camera = DepthCamera(self.client, camera)
        self.scene: Scene | None = None
        self.drone = -1
        self._built: Scene | None = None
        self._frames: deque[np.ndarray] = deque(maxlen=STACK)
        self._controller: quad.VelocityYawController | None = None
        self._kinds: dict[int, str] = {}
        """What each body of the world is (`FlightState.hit`)."""
        self.state: FlightState | None = None

    # --- gymnasium API ------------------------------------------------------------------

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options and "split" in options:
            self.split = check_split(options["split"])
        if (self.depth_noise or self.dropout) and (seed is not None or self._sensor_rng is None):
            self._sensor_rng = self.np_random.spawn(1)[0]  # draws nothing from np_random
        if self.fixed_scene is not None:
            scene = self.fixed_scene
        else:
            scene = generate(self.split, int(self.np_random.integers(2**31)))
        start = scene.draw_start(self.np_random)
        if scene is not self._built:
            self._build(scene)
        p.resetBasePositionAndOrientation(self.drone, start, (0, 0, 0, 1),
                                          physicsClientId=self.client)
        p.resetBaseVelocity(self.drone, (0, 0, 0), (0, 0, 0), physicsClientId=self.client)
        self.scene = scene
        self.state = FlightState(start, 0.0, _dist(start, scene.goal))
        frame = self._render_frame()
        self._frames.clear()
        self._frames.extend([frame] * STACK)  # the paper's queue starts with the first frame
        return self._observation(), self._info()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {NUM_ACTIONS}), not {action!r}")
        last_distance = self.state.distance
        v_des, yaw_des = self._command(int(action))
        self._fly(v_des, yaw_des)
        self._frames.append(self._render_frame())
        self.state.steps += 1
        reward = self._reward(last_distance)
        return (self._observation(), reward, self._terminated(), self._truncated(),
                self._info())

    def render(self) -> np.ndarray | None:
        """The forward camera's colour image (H, W, 3) of the last frame."""
        if self.render_mode != "rgb_array" or self.camera.last_rgb is None:
            return None
        w, h = self.camera.size
        return np.asarray(self.camera.last_rgb, np.uint8).reshape(h, w, 4)[..., :3].copy()

    def close(self) -> None:
        if self.client >= 0:
            p.disconnect(physicsClientId=self.client)
            self.client = -1

    # --- the step's hooks ---------------------------------------------------------------

    def _command(self, action: int) -> tuple[tuple[float, float, float], float]:
        """Final turn = navigator turn + DQN turn; altitude from the DQN alone (§III-D), plus
        the navigator's climb when it has one."""
        s = self.state
        s.navigator_turn_deg = navigator_turn_deg(s.position, s.yaw, self.scene.goal)
        climb = navigator_climb_m_s(s.position, self.scene.goal, self.navigator_climb)
        c = command(action, s.navigator_turn_deg, climb, self.turn_deg)
        yaw_des = s.yaw + math.radians(c.turn_deg)
        v_des = (c.forward_m_s * math.cos(yaw_des), c.forward_m_s * math.sin(yaw_des),
                 c.climb_m_s)
        return v_des, yaw_des

    def _fly(self, v_des: tuple[float, float, float], yaw_des: float) -> None:
        """One decision period of 240 Hz physics; any contact during it is a collision."""
        c, body, controller = self.client, self.drone, self._controller
        thrust, torque = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        for k in range(SUBSTEPS):
            if k % CONTROL_EVERY == 0:
                quat = p.getBasePositionAndOrientation(body, physicsClientId=c)[1]
                vel, omega = p.getBaseVelocity(body, physicsClientId=c)
                thrust, torque = controller(p.getMatrixFromQuaternion(quat), vel, omega, v_des,
                                            yaw_des)
            # thrust along the body z axis through the centre of mass, in the body frame
            p.applyExternalForce(body, -1, thrust, (0, 0, 0), p.LINK_FRAME, physicsClientId=c)
            p.applyExternalTorque(body, -1, torque, p.WORLD_FRAME, physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            contacts = p.getContactPoints(bodyA=body, physicsClientId=c)
            if contacts:
                self.state.collided = True
                self.state.hit = self._kinds.get(contacts[0][2], "unknown")
                break

    def velocity(self) -> tuple[float, float, float]:
        """The drone's velocity now, m/s, world frame."""
        return p.getBaseVelocity(self.drone, physicsClientId=self.client)[0]

    def camera_pose(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """(eye, forward, up) of the camera now, and the flight state updated to the pose."""
        pos, quat = p.getBasePositionAndOrientation(self.drone, physicsClientId=self.client)
        rot = p.getMatrixFromQuaternion(quat)
        self.state.position = pos
        self.state.yaw = math.atan2(rot[3], rot[0])
        self.state.distance = _dist(pos, self.scene.goal)
        forward, up = (rot[0], rot[3], rot[6]), (rot[2], rot[5], rot[8])
        eye = tuple(pos[i] + CAMERA_OFFSET * forward[i] for i in range(3))
        return eye, forward, up

    def _render_frame(self) -> np.ndarray:
        if not (self.depth_noise or self.dropout):
            return self.camera.frame(*self.camera_pose())
        depth = self.camera.frame_metric(*self.camera_pose())
        return quantise(corrupt(depth, self._sensor_rng, self.depth_noise, self.dropout))

    def _observation(self) -> np.ndarray:
        return np.stack(self._frames)

    def _reward(self, last_distance: float) -> float:
        """R = (D_last - D_now) - 50 * collision: the paper's text, not its misprinted eq. (9)
        (`collision_penalty` for the 50); minus the clearance shaping where it is on."""
        s = self.state
        reward = last_distance - s.distance - self.collision_penalty * s.collided
        if self.clearance_penalty:
            short = self.clearance_margin - self.clearance()
            reward -= self.clearance_penalty * max(short, 0.0)
        return float(reward)

    @property
    def policy_env(self) -> PolicyEnv:
        """The settings a policy flying here must have been trained in."""
        return PolicyEnv(camera=self.camera.mode, max_steps=self.max_steps,
                         navigator_climb=self.navigator_climb, turn_deg=self.turn_deg)

    def clearance(self) -> float:
        """Metres from the drone's centre to the nearest solid, horizontally at its height
        (`solids.Solids.clearance`; inf where none is)."""
        return float(self._solids.clearance(np.asarray(self.state.position, float)))

    def _reached_goal(self) -> bool:
        return self.state.distance <= GOAL_RADIUS and not self.state.collided

    def _terminated(self) -> bool:
        return self.state.collided or self._reached_goal()

    def _truncated(self) -> bool:
        return self.state.steps >= self.max_steps and not self._terminated()

    def _info(self) -> dict[str, Any]:
        s = self.state
        return {"position": np.asarray(s.position), "distance": s.distance,
                "collided": s.collided, "hit": s.hit, "reached_goal": self._reached_goal(),
                "navigator_turn_deg": s.navigator_turn_deg, "yaw_deg": math.degrees(s.yaw),
                "steps": s.steps, "scene": self.scene.name,
                "flight_state": self._flight_state()}

    def _flight_state(self) -> np.ndarray:
        """`common.spec.FLIGHT_STATE` now: the goal's height above the drone, the horizontal
        distance to it, and the range straight down from the drone's centre to the first
        thing below (a ray from just under its body; `GROUND_RANGE_M` if nothing is hit)."""
        (x, y, z), goal = self.state.position, self.scene.goal
        hit = p.rayTest((x, y, z - quad.BODY_HEIGHT), (x, y, z - GROUND_RANGE_M),
                        physicsClientId=self.client)[0]
        below = GROUND_RANGE_M if hit[0] < 0 else min(max(z - hit[3][2], 0.0), GROUND_RANGE_M)
        return np.array([goal[2] - z, math.hypot(goal[0] - x, goal[1] - y), below], np.float32)

    # --- the world ----------------------------------------------------------------------

    def _build(self, scene: Scene) -> None:
        """(Re)create the PyBullet world for `scene`: ground, ceiling, houses, obstacles (and
        their `Solids`, which the clearance measures)."""
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -quad.GRAVITY, physicsClientId=c)
        p.setTimeStep(1.0 / quad.PHYSICS_HZ, physicsClientId=c)
        extent = max(200.0, 4 * abs(scene.goal[0]))
        kinds = {_box(c, (0, 0, -0.05), (extent, extent, 0.05)): "ground",
                 _box(c, (0, 0, scene.ceiling + 0.05), (extent, extent, 0.05)): "ceiling"}
        for h in scene.houses:
            kinds[_box(c, (*h.center, h.size[2] / 2),
                       (h.size[0] / 2, h.size[1] / 2, h.size[2] / 2))] = "house"
        for o in scene.obstacles:
            kinds[_obstacle(c, o, scene.ceiling)] = o.kind
        self._kinds = kinds
        self._solids = Solids(scene)
        start = scene.draw_start(np.random.default_rng(0))
        self.drone = quad.create_body(c, start, 0.0)
        inertia = p.getDynamicsInfo(self.drone, -1, physicsClientId=c)[2]
        self._controller = quad.VelocityYawController(tuple(inertia))
        self._built = scene


def _dist(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


def _box(c: int, center: tuple[float, ...], half: tuple[float, ...], yaw_deg: float = 0.0) -> int:
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
    orn = p.getQuaternionFromEuler((0, 0, math.radians(yaw_deg)))
    return p.createMultiBody(0, col, vis, center, orn, physicsClientId=c)


def _obstacle(c: int, o: Obstacle, ceiling: float) -> int:
    x, y = o.center
    if o.kind == "cube":
        return _box(c, (x, y, o.size / 2), (o.size / 2,) * 3, o.yaw_deg)
    if o.kind == "wall":  # `length` runs across the heading `yaw_deg`
        return _box(c, (x, y, o.height / 2), (o.thickness / 2, o.length / 2, o.height / 2),
                    o.yaw_deg)
    col = p.createCollisionShape(p.GEOM_CYLINDER, radius=o.radius, height=ceiling,
                                 physicsClientId=c)
    vis = p.createVisualShape(p.GEOM_CYLINDER, radius=o.radius, length=ceiling,
                              physicsClientId=c)
    return p.createMultiBody(0, col, vis, (x, y, ceiling / 2), physicsClientId=c)
