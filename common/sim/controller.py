"""Morphology-aware low-level controller: pure numpy, no MuJoCo.

Cascade, run at the control rate:
    velocity command (body-yaw frame) -> desired acceleration -> desired attitude + collective
    thrust -> body torques -> allocation with A(xi) rebuilt from the current rotor positions ->
    thrust clipping that sacrifices yaw first, then roll/pitch, and keeps collective thrust.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81


def allocation_matrix(rotor_xy: np.ndarray, spin: np.ndarray, yaw_coef: float) -> np.ndarray:
    """A(xi): rotor thrusts (4,) -> [collective thrust, roll, pitch, yaw torque] in the body frame.

    rotor_xy are the rotor positions (4, 2) relative to the centre of mass (x forward, y left).
    Roll torque is y * f, pitch torque is -x * f, yaw torque is spin * yaw_coef * f.
    """
    a = np.empty((4, 4))
    a[0] = 1.0
    a[1] = rotor_xy[:, 1]
    a[2] = -rotor_xy[:, 0]
    a[3] = spin * yaw_coef
    return a


class Mixer:
    """Inverts A(xi) and clips thrusts to [0, f_max] with priority: thrust > roll/pitch > yaw.

    Runs at the control rate on 4-vectors, where numpy's per-call overhead is most of the cost: the
    arithmetic is plain floats, and A(xi)^-1 is kept until the rotor positions change."""

    def __init__(self, max_thrust: float, spin, yaw_coef: float):
        self.max_thrust = float(max_thrust)
        self.spin = np.asarray(spin, dtype=float)
        self.yaw_coef = float(yaw_coef)
        self._xy_key: bytes | None = None
        self._a_inv: list[list[float]] = []

    def _inverse(self, rotor_xy: np.ndarray) -> list[list[float]]:
        key = np.ascontiguousarray(rotor_xy, dtype=float).tobytes()
        if key != self._xy_key:
            self._a_inv = np.linalg.inv(allocation_matrix(rotor_xy, self.spin, self.yaw_coef)).tolist()
            self._xy_key = key
        return self._a_inv

    def mix(self, rotor_xy: np.ndarray, wrench) -> np.ndarray:
        """Rotor thrusts (4,) that realise `wrench` = [T, tau_x, tau_y, tau_z] as far as the limits allow."""
        a_inv = self._inverse(rotor_xy)
        t, tx, ty, tz = (float(w) for w in wrench)
        f_max = self.max_thrust
        # Keep collective thrust, then add as much roll/pitch as fits, then as much yaw as fits.
        base = [min(max(row[0] * t, 0.0), f_max) for row in a_inv]
        roll_pitch = [row[1] * tx + row[2] * ty for row in a_inv]
        s_rp = self._max_scale(base, roll_pitch)
        base = [b + s_rp * d for b, d in zip(base, roll_pitch, strict=True)]
        yaw = [row[3] * tz for row in a_inv]
        s_yaw = self._max_scale(base, yaw)
        return np.array([min(max(b + s_yaw * d, 0.0), f_max) for b, d in zip(base, yaw, strict=True)])

    def _max_scale(self, base, direction) -> float:
        """Largest s in [0, 1] with 0 <= base + s * direction <= max_thrust (componentwise)."""
        s = 1.0
        for b, d in zip(base, direction, strict=True):
            if d > 1e-12:
                s = min(s, (self.max_thrust - b) / d)
            elif d < -1e-12:
                s = min(s, -b / d)
        return max(s, 0.0)


def _cross(a, b) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(v) -> tuple[float, float, float]:
    n = math.sqrt(_dot(v, v))
    return (v[0] / n, v[1] / n, v[2] / n)


@dataclass(frozen=True)
class ControllerGains:
    vel_p: tuple[float, float, float] = (2.2, 2.2, 3.0)  # 1/s: velocity error -> acceleration
    vel_i: tuple[float, float, float] = (0.3, 0.3, 2.0)
    max_tilt: float = 0.6  # rad
    max_acc_z: float = 6.0
    att_p: tuple[float, float, float] = (110.0, 110.0, 20.0)  # 1/s^2, scaled by inertia
    att_d: tuple[float, float, float] = (18.0, 18.0, 6.0)  # 1/s, scaled by inertia
    integral_limit: float = 2.0


class VelocityController:
    """Tracks [vx, vy, vz, yaw_rate] commands given in the body-yaw frame."""

    def __init__(self, mass: float, inertia: np.ndarray, mixer: Mixer, gains: ControllerGains | None = None):
        self.mass = float(mass)
        self.inertia = np.asarray(inertia, dtype=float)
        self.mixer = mixer
        self.gains = gains or ControllerGains()
        # Plain floats: the controller runs 5 times per env step on 3-vectors (numpy's per-call overhead
        # made it about 3x slower).
        self._kvp = tuple(float(k) for k in self.gains.vel_p)
        self._kvi = tuple(float(k) for k in self.gains.vel_i)
        self._kap = tuple(float(k) * float(i) for k, i in zip(self.gains.att_p, self.inertia, strict=True))
        self._kad = tuple(float(k) * float(i) for k, i in zip(self.gains.att_d, self.inertia, strict=True))
        self._integral = [0.0, 0.0, 0.0]

    def reset(self) -> None:
        self._integral = [0.0, 0.0, 0.0]

    def compute(
        self,
        command: np.ndarray,
        vel_world: np.ndarray,
        rot: np.ndarray,
        omega_body: np.ndarray,
        rotor_xy: np.ndarray,
        dt: float,
        efficiency: float = 1.0,
    ) -> np.ndarray:
        """Rotor thrust commands (4,) for one control step. `rot` is the body-to-world rotation (3, 3).

        `efficiency` is the known thrust fraction that reaches the airframe (rotor interference):
        commands are raised to compensate, and clipped to what the motors can give.
        """
        g = self.gains
        r = rot.tolist()
        yaw = math.atan2(r[1][0], r[0][0])
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy, vz, yaw_rate = (float(x) for x in command)
        vw = vel_world.tolist()
        err = (c * vx - s * vy - vw[0], s * vx + c * vy - vw[1], vz - vw[2])
        lim = g.integral_limit
        self._integral = [min(max(i + e * dt, -lim), lim) for i, e in zip(self._integral, err, strict=True)]
        acc = [kp * e + ki * i for kp, ki, e, i in zip(self._kvp, self._kvi, err, self._integral, strict=True)]
        acc[2] = min(max(acc[2], -g.max_acc_z), g.max_acc_z)
        # Desired thrust direction, tilt limited.
        f = [acc[0], acc[1], max(acc[2] + GRAVITY, 0.2 * GRAVITY)]
        horiz = math.hypot(f[0], f[1])
        max_h = f[2] * math.tan(g.max_tilt)
        if horiz > max_h:
            f[0] *= max_h / horiz
            f[1] *= max_h / horiz
        b3d = _unit(f)
        cols = tuple(zip(*r, strict=True))  # the body axes in the world frame
        thrust = self.mass * _dot(f, cols[2])
        # Desired rotation with the current yaw heading; yaw itself is rate controlled.
        b2d = _unit(_cross(b3d, (c, s, 0.0)))
        b1d = _cross(b2d, b3d)
        # e = rd^T rot - rot^T rd (rd's columns b1d, b2d, b3d); its vee map.
        e_rot = (0.5 * (_dot(b3d, cols[1]) - _dot(cols[2], b2d)),
                 0.5 * (_dot(b1d, cols[2]) - _dot(cols[0], b3d)),
                 0.5 * (_dot(b2d, cols[0]) - _dot(cols[1], b1d)))
        w = omega_body.tolist()
        e_omega = (w[0], w[1], w[2] - yaw_rate)
        scale = 1.0 / max(efficiency, 1e-3)
        wrench = [max(thrust, 0.0) * scale] + [
            (-kp * er - kd * eo) * scale for kp, kd, er, eo in zip(self._kap, self._kad, e_rot, e_omega, strict=True)]
        return self.mixer.mix(rotor_xy, wrench)
