"""Morphology-aware low-level controller: pure numpy, no MuJoCo.

Cascade, run at the control rate:
    velocity command (body-yaw frame) -> desired acceleration -> desired attitude + collective
    thrust -> body torques -> allocation with A(xi) rebuilt from the current rotor positions ->
    thrust clipping that sacrifices yaw first, then roll/pitch, and keeps collective thrust.
"""

from __future__ import annotations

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
    """Inverts A(xi) and clips thrusts to [0, f_max] with priority: thrust > roll/pitch > yaw."""

    def __init__(self, max_thrust: float, spin, yaw_coef: float):
        self.max_thrust = float(max_thrust)
        self.spin = np.asarray(spin, dtype=float)
        self.yaw_coef = float(yaw_coef)

    def mix(self, rotor_xy: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """Rotor thrusts (4,) that realise `wrench` = [T, tau_x, tau_y, tau_z] as far as the limits allow."""
        a_inv = np.linalg.inv(allocation_matrix(rotor_xy, self.spin, self.yaw_coef))
        t, tx, ty, tz = wrench
        collective = a_inv[:, 0] * t
        roll_pitch = a_inv[:, 1] * tx + a_inv[:, 2] * ty
        yaw = a_inv[:, 3] * tz
        # Keep collective thrust, then add as much roll/pitch as fits, then as much yaw as fits.
        base = np.clip(collective, 0.0, self.max_thrust)
        s_rp = self._max_scale(base, roll_pitch)
        base = base + s_rp * roll_pitch
        s_yaw = self._max_scale(base, yaw)
        return np.clip(base + s_yaw * yaw, 0.0, self.max_thrust)

    def _max_scale(self, base: np.ndarray, direction: np.ndarray) -> float:
        """Largest s in [0, 1] with 0 <= base + s * direction <= max_thrust (componentwise)."""
        s = 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            up = np.where(direction > 1e-12, (self.max_thrust - base) / direction, np.inf)
            down = np.where(direction < -1e-12, -base / direction, np.inf)
        s = min(s, float(up.min()), float(down.min()))
        return max(s, 0.0)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~45 us per call in axis bookkeeping; this is the 3-vector formula.
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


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
        self._kvp = np.asarray(self.gains.vel_p)
        self._kvi = np.asarray(self.gains.vel_i)
        self._kap = np.asarray(self.gains.att_p) * self.inertia
        self._kad = np.asarray(self.gains.att_d) * self.inertia
        self._integral = np.zeros(3)

    def reset(self) -> None:
        self._integral[:] = 0.0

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
        yaw = np.arctan2(rot[1, 0], rot[0, 0])
        c, s = np.cos(yaw), np.sin(yaw)
        vx, vy, vz, yaw_rate = command
        v_cmd = np.array([c * vx - s * vy, s * vx + c * vy, vz])
        err = v_cmd - vel_world
        self._integral += err * dt
        np.clip(self._integral, -g.integral_limit, g.integral_limit, out=self._integral)
        acc = self._kvp * err + self._kvi * self._integral
        acc[2] = min(max(acc[2], -g.max_acc_z), g.max_acc_z)
        # Desired thrust direction, tilt limited.
        f = np.array([acc[0], acc[1], acc[2] + GRAVITY])
        f[2] = max(f[2], 0.2 * GRAVITY)
        horiz = np.hypot(f[0], f[1])
        max_h = f[2] * np.tan(g.max_tilt)
        if horiz > max_h:
            f[:2] *= max_h / horiz
        b3d = f / np.linalg.norm(f)
        b3 = rot[:, 2]
        thrust = self.mass * float(np.dot(f, b3))
        # Desired rotation with the current yaw heading; yaw itself is rate controlled.
        b2d = _cross(b3d, np.array([c, s, 0.0]))
        b2d /= np.linalg.norm(b2d)
        b1d = _cross(b2d, b3d)
        rd = np.column_stack([b1d, b2d, b3d])
        e = rd.T @ rot - rot.T @ rd
        e_rot = 0.5 * np.array([e[2, 1], e[0, 2], e[1, 0]])
        e_omega = omega_body - np.array([0.0, 0.0, yaw_rate])
        torque = -self._kap * e_rot - self._kad * e_omega
        wrench = np.array([max(thrust, 0.0), *torque]) / max(efficiency, 1e-3)
        return self.mixer.mix(rotor_xy, wrench)
