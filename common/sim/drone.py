"""The squeezable quadrotor: parameters, rotor geometry as a function of the squeeze angle, MJCF.

Four identical arms hinge on vertical axes at the corners of the central body. One squeezing angle
xi turns all four at once (joint equality constraints), folding the arms toward the body's x axis:
xi = 0 is the X configuration, xi = xi_max is the H configuration whose lateral width (prop tip to
prop tip) is 52.4 % of the X width. Rotor thrust acts on sites at the arm tips, so the thrust
geometry, the roll authority and the inertia all follow xi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Arm order everywhere: front-left, front-right, rear-left, rear-right.
ARM_NAMES = ("fl", "fr", "rl", "rr")
# Angle of each arm from +x at xi = 0 (X configuration), and the sign with which xi turns it.
_ARM_BASE_DEG = (45.0, -45.0, 135.0, -135.0)
_ARM_TURN_SIGN = (-1.0, 1.0, 1.0, -1.0)
# Spin direction of each rotor (+1: yaw reaction torque about +z), diagonal pairs alike.
ROTOR_SPIN = (1.0, -1.0, -1.0, 1.0)

WIDTH_RATIO = 0.524  # H width / X width, from the paper


@dataclass(frozen=True)
class DroneParams:
    """Physical parameters. The defaults give a 0.47 m X width and a 1.1 kg, thrust-to-weight 2.4 drone."""

    body_half: tuple[float, float, float] = (0.07, 0.05, 0.025)  # central box half extents (m)
    body_mass: float = 0.78
    hinge_x: float = 0.05  # hinge position (+-x, +-y) on the body (m)
    hinge_y: float = 0.03
    arm_length: float = 0.2051  # hinge to rotor axis (m)
    arm_radius: float = 0.008
    arm_mass: float = 0.045
    prop_radius: float = 0.06
    prop_half_height: float = 0.006
    prop_mass: float = 0.035  # motor + prop, at the arm tip
    max_thrust: float = 6.5  # per rotor (N)
    yaw_coef: float = 0.016  # reaction torque / thrust (m)
    motor_tau: float = 0.025  # first-order motor lag (s)
    servo_stroke_s: float = 0.45  # time for a full X -> H stroke (s)
    servo_kp: float = 12.0  # arm position servo gain (N m / rad)
    servo_kv: float = 0.4
    interference_loss: float = 0.15  # thrust fraction lost at zero prop-to-prop clearance
    interference_clearance: float = 0.06  # clearance (m) below which interference starts

    @property
    def mass(self) -> float:
        return self.body_mass + 4 * (self.arm_mass + self.prop_mass)

    @property
    def xi_max(self) -> float:
        """Squeeze angle (rad) at which the lateral width is WIDTH_RATIO of the X width."""
        target_half = WIDTH_RATIO * self.half_width(0.0)
        s = (target_half - self.hinge_y - self.prop_radius) / self.arm_length
        return math.radians(45.0) - math.asin(s)

    def half_width(self, xi: float) -> float:
        """Lateral half width (m) of the collision geometry at squeeze angle xi (prop tips bound it)."""
        return self.hinge_y + self.arm_length * math.sin(math.radians(45.0) - xi) + self.prop_radius

    @property
    def servo_speed(self) -> float:
        """Maximum squeeze rate (rad/s)."""
        return self.xi_max / self.servo_stroke_s


def arm_angles(xi: float) -> np.ndarray:
    """Angle of each arm from the body +x axis (rad) at squeeze angle xi."""
    base = np.radians(_ARM_BASE_DEG)
    return base + np.asarray(_ARM_TURN_SIGN) * xi


def rotor_positions(params: DroneParams, xi: float) -> np.ndarray:
    """Rotor axis positions (4, 2) in the body frame (x forward, y left) at squeeze angle xi."""
    hinges = _hinges(params)
    ang = arm_angles(xi)
    return hinges + params.arm_length * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def interference_factor(params: DroneParams, rotor_xy: np.ndarray) -> float:
    """Thrust multiplier (<= 1) from rotor interference when neighbouring props come close in H.

    `rotor_xy` are the rotor positions (4, 2), measured or from `rotor_positions`.
    """
    pos = rotor_xy
    gap = abs(pos[0, 1] - pos[1, 1]) - 2 * params.prop_radius  # front pair, prop edge to prop edge
    if gap >= params.interference_clearance:
        return 1.0
    frac = (params.interference_clearance - max(gap, 0.0)) / params.interference_clearance
    return 1.0 - params.interference_loss * frac


def _hinges(params: DroneParams) -> np.ndarray:
    return np.array(
        [
            [params.hinge_x, params.hinge_y],
            [params.hinge_x, -params.hinge_y],
            [-params.hinge_x, params.hinge_y],
            [-params.hinge_x, -params.hinge_y],
        ]
    )


# Geom group of the drone's own geoms: hidden from its depth camera.
DRONE_GEOM_GROUP = 3


def drone_mjcf(params: DroneParams, fixed: bool, fixed_xi: float = 0.0) -> tuple[str, str, str]:
    """MJCF fragments (worldbody, equality, actuator) for the drone.

    `fixed` welds the arms at squeeze angle `fixed_xi` (0: the X configuration, `xi_max`: H).
    """
    p = params
    bx, by, bz = p.body_half
    g = DRONE_GEOM_GROUP
    arms = []
    for i, name in enumerate(ARM_NAMES):
        hx, hy = _hinges(p)[i]
        ang = float(arm_angles(fixed_xi if fixed else 0.0)[i])
        axis = f"0 0 {_ARM_TURN_SIGN[i]:g}"
        joint = (
            ""
            if fixed
            else f'<joint name="arm_{name}" type="hinge" axis="{axis}" range="-0.02 {p.xi_max + 0.02:.5f}" '
            f'limited="true" damping="0.02" armature="0.0005"/>'
        )
        tip = p.arm_length
        arms.append(
            f"""
      <body name="arm_{name}" pos="{hx:.5f} {hy:.5f} 0" euler="0 0 {ang:.6f}">
        {joint}
        <geom name="arm_{name}" type="capsule" fromto="0 0 0 {tip - p.prop_radius * 0.5:.5f} 0 0"
              size="{p.arm_radius}" mass="{p.arm_mass}" group="{g}" contype="1" conaffinity="0" rgba="0.2 0.2 0.25 1"/>
        <geom name="prop_{name}" type="cylinder" pos="{tip:.5f} 0 {bz + p.prop_half_height:.5f}"
              size="{p.prop_radius} {p.prop_half_height}" mass="{p.prop_mass}" group="{g}" contype="1" conaffinity="0"
              rgba="0.9 0.5 0.1 0.8"/>
        <site name="rotor_{name}" pos="{tip:.5f} 0 {bz:.5f}" size="0.01"/>
      </body>"""
        )
    worldbody = f"""
    <body name="drone" pos="0 0 1">
      <freejoint name="drone"/>
      <geom name="drone_body" type="box" size="{bx} {by} {bz}" mass="{p.body_mass}" group="{g}"
            contype="1" conaffinity="0" rgba="0.15 0.35 0.8 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <camera name="depth" pos="{bx + 0.005:.4f} 0 0" xyaxes="0 -1 0 0 0 1" fovy="58"/>
      <camera name="chase" mode="track" pos="-1.8 0 0.7" xyaxes="0 -1 0 0.35 0 1" fovy="60"/>
      {''.join(arms)}
    </body>"""
    equality = ""
    if not fixed:
        equality = "".join(
            f'<joint joint1="arm_{n}" joint2="arm_fl" polycoef="0 1 0 0 0" solref="0.005 1"/>'
            for n in ARM_NAMES[1:]
        )
    actuators = []
    for i, name in enumerate(ARM_NAMES):
        actuators.append(
            f'<general name="thrust_{name}" site="rotor_{name}" gear="0 0 1 0 0 {ROTOR_SPIN[i] * p.yaw_coef:g}" '
            f'ctrllimited="true" ctrlrange="0 {p.max_thrust}" dyntype="filterexact" dynprm="{p.motor_tau}"/>'
        )
    if not fixed:
        actuators.append(
            f'<position name="squeeze" joint="arm_fl" kp="{p.servo_kp}" kv="{p.servo_kv}" '
            f'ctrllimited="true" ctrlrange="0 {p.xi_max:.5f}"/>'
        )
    return worldbody, equality, "".join(actuators)
