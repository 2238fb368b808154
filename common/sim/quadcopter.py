"""A force-driven quadcopter and its cascaded velocity/yaw controller (docs/design.md §1.3).

The body is a rigid box of `MASS` kg and `SPAN` m span (like AirSim's default quad). It is not
teleported: each physics step applies a thrust along the body's z axis and a torque, both
computed by a cascaded controller in the spirit of AirSim's `moveByVelocity` and
gym-pybullet-drones' `DSLPIDControl`:

  velocity error --P--> desired acceleration --> thrust vector (tilt limited)
  thrust vector + yaw setpoint --> desired attitude --PD (geometric, Lee et al. 2010)--> torque

so the drone tilts to accelerate, overshoots, and can hit things while it turns. The
controller runs at `CONTROL_HZ`, slower than the 240 Hz physics (the physics rate and the
control rate are separate, as in gym-pybullet-drones), holding its output in between.

Plain-float maths on purpose: the controller runs 24 times per env step and numpy's per-call
overhead on 3-vectors would cost more than the physics (see `bench/env_bench.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pybullet as p

MASS = 1.0
"""kg. Our choice: about AirSim's default quad."""
SPAN = 0.5
"""m, the body's extent along x and y. Our choice: about AirSim's default quad."""
BODY_HEIGHT = 0.12
"""m. Our choice."""
GRAVITY = 9.81
PHYSICS_HZ = 240
"""Physics rate, Hz. Our choice (PyBullet's default step)."""
CONTROL_HZ = 48
"""Controller rate; must divide PHYSICS_HZ. Our choice (5 physics steps per control step)."""
MAX_TILT = math.radians(30.0)
"""Tilt limit of the commanded thrust vector. Our choice."""
MAX_THRUST = 2.5 * MASS * GRAVITY
"""N, a thrust-to-weight ratio of 2.5. Our choice."""


@dataclass(frozen=True)
class Gains:
    velocity: float = 3.0
    """1/s: desired acceleration per m/s of velocity error."""
    max_accel: float = 6.0
    """m/s^2 cap on the commanded acceleration (each axis)."""
    attitude: float = 120.0
    """rad/s^2 per rad of attitude error (natural frequency ~11 rad/s)."""
    rate: float = 20.0
    """rad/s^2 per rad/s of body rate (damping ratio ~0.9)."""


def create_body(client: int, position: tuple[float, float, float], yaw: float) -> int:
    """Create the drone's rigid body; its inertia is PyBullet's for a solid box."""
    half = (SPAN / 2, SPAN / 2, BODY_HEIGHT / 2)
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    body = p.createMultiBody(MASS, shape, -1, position, p.getQuaternionFromEuler((0, 0, yaw)),
                             physicsClientId=client)
    return body


class VelocityYawController:
    """Turns a world-frame velocity setpoint and a yaw setpoint into a force and a torque."""

    def __init__(self, inertia: tuple[float, float, float], gains: Gains = Gains()) -> None:
        self.inertia = inertia
        self.gains = gains

    def __call__(
        self,
        rot: tuple[float, ...],
        velocity: tuple[float, float, float],
        omega_world: tuple[float, float, float],
        v_des: tuple[float, float, float],
        yaw_des: float,
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """`rot` is the row-major body-to-world rotation matrix (PyBullet's 9-tuple).

        Returns (thrust, torque): the thrust force in the body frame (along body z) and the
        torque in the world frame.
        """
        g = self.gains
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        # Outer loop: velocity error -> desired acceleration -> desired thrust vector.
        ax = _clip(g.velocity * (v_des[0] - velocity[0]), g.max_accel)
        ay = _clip(g.velocity * (v_des[1] - velocity[1]), g.max_accel)
        az = _clip(g.velocity * (v_des[2] - velocity[2]), g.max_accel)
        fx, fy, fz = MASS * ax, MASS * ay, MASS * (az + GRAVITY)
        fz = max(fz, 0.1 * MASS * GRAVITY)
        horizontal = math.hypot(fx, fy)
        limit = fz * math.tan(MAX_TILT)
        if horizontal > limit:
            fx, fy = fx * limit / horizontal, fy * limit / horizontal
        # Thrust is what the current attitude can deliver along the body z axis.
        thrust = min(max(fx * r02 + fy * r12 + fz * r22, 0.0), MAX_THRUST)
        # Desired attitude: body z along the thrust vector, body x towards the yaw setpoint.
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        b3x, b3y, b3z = fx / norm, fy / norm, fz / norm
        cx, cy = math.cos(yaw_des), math.sin(yaw_des)
        b2x, b2y, b2z = -b3z * cy, b3z * cx, b3x * cy - b3y * cx  # b3 x (cx, cy, 0)
        n2 = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
        b2x, b2y, b2z = b2x / n2, b2y / n2, b2z / n2
        b1x, b1y, b1z = b2y * b3z - b2z * b3y, b2z * b3x - b2x * b3z, b2x * b3y - b2y * b3x
        # e_R = 0.5 vee(Rd^T R - R^T Rd); with M = Rd^T R, vee(M - M^T) / 2.
        m01 = b1x * r01 + b1y * r11 + b1z * r21
        m10 = b2x * r00 + b2y * r10 + b2z * r20
        m02 = b1x * r02 + b1y * r12 + b1z * r22
        m20 = b3x * r00 + b3y * r10 + b3z * r20
        m12 = b2x * r02 + b2y * r12 + b2z * r22
        m21 = b3x * r01 + b3y * r11 + b3z * r21
        ex, ey, ez = 0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01)
        # Body rates = R^T omega_world.
        wx = r00 * omega_world[0] + r10 * omega_world[1] + r20 * omega_world[2]
        wy = r01 * omega_world[0] + r11 * omega_world[1] + r21 * omega_world[2]
        wz = r02 * omega_world[0] + r12 * omega_world[1] + r22 * omega_world[2]
        ix, iy, iz = self.inertia
        tx = -ix * (g.attitude * ex + g.rate * wx)
        ty = -iy * (g.attitude * ey + g.rate * wy)
        tz = -iz * (g.attitude * ez + g.rate * wz)
        torque = (r00 * tx + r01 * ty + r02 * tz, r10 * tx + r11 * ty + r12 * tz,
                  r20 * tx + r21 * ty + r22 * tz)
        return (0.0, 0.0, thrust), torque


def _clip(x: float, limit: float) -> float:
    return limit if x > limit else -limit if x < -limit else x
