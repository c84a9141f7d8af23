"""A privileged scripted pilot: it reads the scene (gap, person) instead of depth. For demos and tests."""

from __future__ import annotations

import numpy as np

from common.sim.env import SqueezeDroneEnv


class ScriptedPilot:
    """Flies straight at the gap centre, squeezes before the wall, then flies to the person.

    `squeeze=False` keeps the X configuration (what a rigid drone would have to do).
    """

    def __init__(self, env: SqueezeDroneEnv, squeeze: bool = True, cruise: float = 0.8,
                 squeeze_distance: float = 1.0):
        self.env = env
        self.squeeze = squeeze
        self.cruise = cruise
        self.squeeze_distance = squeeze_distance

    @classmethod
    def for_env(cls, env) -> ScriptedPilot:
        """The pilot of `env` (a Gymnasium env, wrapped or not) for the body it flies: it squeezes only a
        squeezable drone (a welded body ignores the squeeze action; its pilot commands X, -1)."""
        raw = env.unwrapped
        return cls(raw, squeeze=raw.morphology == "squeezable")

    def act(self, obs=None) -> np.ndarray:
        e = self.env
        d = e.data
        pos = d.qpos[0:3]
        rot = e.rotation
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        gap = np.array(e.scene.gap_center)
        wall_dx = gap[0] - pos[0]
        if not e.gap_passed and wall_dx > -0.4:
            target = gap.copy()
            lateral = np.array([target[1] - pos[1], target[2] - pos[2]])
            misaligned = float(np.abs(lateral).max())
            speed = self.cruise
            if wall_dx < 1.6:  # close to the wall: only advance once centred on the gap
                speed = self.cruise * float(np.clip(1.0 - misaligned / 0.06, 0.0, 1.0))
            v = np.array([speed, 2.5 * lateral[0], 2.5 * lateral[1]])
            squeeze = 1.0 if (self.squeeze and wall_dx < self.squeeze_distance) else -1.0
        else:
            person = np.array(e.scene.person_pos)
            to = person[:2] - pos[:2]
            dist = float(np.linalg.norm(to))
            v_xy = to / max(dist, 1e-6) * min(self.cruise * 1.5, dist)
            v = np.array([v_xy[0], v_xy[1], 2.0 * (1.2 - pos[2])])
            squeeze = 1.0 if (self.squeeze and wall_dx > -1.0) else -1.0
        c, s = np.cos(yaw), np.sin(yaw)
        v_body = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])
        a = np.empty(5, dtype=np.float32)
        a[:3] = v_body / e.act_scale[:3]
        a[3] = -2.0 * yaw / e.act_scale[3]
        a[4] = squeeze
        return np.clip(a, -1.0, 1.0)
