"""`mac/SqueezeDrone-v0`: a squeezable quadrotor flies down a hallway, through a narrow gap, to a person."""

from __future__ import annotations

import math
from dataclasses import replace

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from common.sim.camera import DEFAULT_DEPTH_SHAPE, ChaseCamera, DepthCamera
from common.sim.controller import Mixer, VelocityController
from common.sim.drone import ARM_NAMES, ROTOR_SPIN, DroneParams, drone_mjcf, interference_factor
from common.sim.scene import Scene, SceneBodies, SceneParams, generate_scene, scene_mjcf

MORPHOLOGIES = ("squeezable", "fixed")


class SqueezeDroneEnv(gym.Env):
    """Vision-based navigation of a squeezable quadrotor through a gap narrower than its X width.

    ## Description
    A quadrotor with four arms on vertical hinges, all driven by one squeezing angle xi, flies down
    a hallway (floor, ceiling, side walls). A wall across the hallway has one gap (0.50 x 0.50 m by
    default); the drone's X-configuration width (prop tip to prop tip) is 0.47 m, and squeezing to
    the H configuration shrinks it to 52.4 % (0.246 m). Columns and boxes stand before and after the
    wall; a target person waits at the far end. Gap position, obstacles, the person and the start
    pose are redrawn every episode from the environment's seed. A morphology-aware low-level
    controller turns the policy's velocity commands into four rotor thrusts at `control_hz`,
    rebuilding its allocation matrix A(xi) from the current rotor positions at every control step.
    Squeezing has a physical price only: less roll authority (rotors move toward the body's x axis)
    and, where props come close in H, a rotor-interference thrust loss (`interference_loss`).

    ## Action space
    `Box(-1, 1, (5,), float32)`: `[vx, vy, vz, yaw_rate, squeeze]`. Velocities are in the body-yaw
    frame, scaled by `max_speed_xy` (2 m/s), `max_speed_z` (1 m/s) and `max_yaw_rate` (pi/3 rad/s).
    `squeeze` maps linearly to the servo target: -1 -> xi = 0 (X), +1 -> xi = xi_max (H). The servo
    is speed limited (a full stroke takes `DroneParams.servo_stroke_s`, 0.45 s). For
    `morphology="fixed"` the arms are welded at X and the squeeze action is ignored.

    ## Observation space
    `Dict(depth=Box(0, 1, (1, H, W), float32), xi=Box(0, 1, (1,), float32))`. `depth` is the
    forward depth camera (87 x 58 degree field of view like a RealSense at 848 x 480), distance /
    `max_depth` clipped to [0, 1]; the drone's own geoms are invisible to it. `xi` is the measured
    squeeze angle normalised by xi_max (0 = X, 1 = H).

    ## Rewards
    - `reward_progress`: `progress_weight` x decrease of the route distance to the person (through
      the gap centre until the gap is passed, then straight).
    - `reward_success`: `success_bonus` on reaching the person.
    - `reward_collision`: `-collision_penalty` on any contact with the scene.
    No term depends on xi. Each term is in `info`; they sum to the reward.

    ## Episode end
    Terminates on contact with the scene (collision), on reaching the person (horizontal distance
    below `success_radius`), or on leaving the hallway through its open ends. Truncation at 1 000
    steps is left to `TimeLimit` (`gymnasium.make` adds it).

    ## Info
    `is_success`, `gap_passed`, `collision`, `out_of_bounds`, `xi` (normalised), `xi_rad`,
    `width_m` (current lateral width from the arm geometry; `width_m()` measures it from the collision
    geoms), `distance_to_person`, and the `reward_*` terms.

    ## Arguments
    `morphology` ("squeezable" | "fixed"), `depth_shape` (H, W; (480, 848) reproduces the paper),
    `max_depth`, `policy_hz`, `control_hz`, `timestep`, `max_speed_xy`, `max_speed_z`,
    `max_yaw_rate`, `progress_weight`, `success_bonus`, `collision_penalty`, `success_radius`,
    `gap_width` / `gap_height` (a size or a (min, max) range), `interference_loss`, `drone`
    (DroneParams), `scene` (SceneParams), `render_mode` ("rgb_array" for a chase camera).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        morphology: str = "squeezable",
        depth_shape: tuple[int, int] = DEFAULT_DEPTH_SHAPE,
        max_depth: float = 10.0,
        policy_hz: float = 20.0,
        control_hz: float = 100.0,
        timestep: float = 0.005,
        max_speed_xy: float = 2.0,
        max_speed_z: float = 1.0,
        max_yaw_rate: float = math.pi / 3,
        progress_weight: float = 10.0,
        success_bonus: float = 100.0,
        collision_penalty: float = 50.0,
        success_radius: float = 0.8,
        gap_width: float | tuple[float, float] = 0.5,
        gap_height: float | tuple[float, float] = 0.5,
        interference_loss: float | None = None,
        drone: DroneParams | None = None,
        scene: SceneParams | None = None,
        render_mode: str | None = None,
    ):
        if morphology not in MORPHOLOGIES:
            raise ValueError(f"morphology must be one of {MORPHOLOGIES}, got {morphology!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.morphology = morphology
        self.fixed = morphology == "fixed"
        self.drone = drone or DroneParams()
        if interference_loss is not None:
            self.drone = replace(self.drone, interference_loss=float(interference_loss))
        sp = scene or SceneParams()
        self.scene_params = replace(sp, gap_width=_range(gap_width), gap_height=_range(gap_height))
        self.depth_shape = (int(depth_shape[0]), int(depth_shape[1]))
        self.max_depth = float(max_depth)
        self.timestep = float(timestep)
        self.n_substeps = max(1, round(1.0 / (policy_hz * timestep)))
        self.control_every = max(1, round(1.0 / (control_hz * timestep)))
        self.act_scale = np.array([max_speed_xy, max_speed_xy, max_speed_z, max_yaw_rate])
        self.progress_weight = float(progress_weight)
        self.success_bonus = float(success_bonus)
        self.collision_penalty = float(collision_penalty)
        self.success_radius = float(success_radius)
        self.render_mode = render_mode

        self.model = mujoco.MjModel.from_xml_string(self._mjcf())
        self.data = mujoco.MjData(self.model)
        self._ids()
        self._scene_bodies = SceneBodies(self.model, self.scene_params)
        self._camera = DepthCamera(self.model, self.depth_shape, self.max_depth)
        self._chase = ChaseCamera(self.model) if render_mode == "rgb_array" else None
        mixer = Mixer(self.drone.max_thrust, ROTOR_SPIN, self.drone.yaw_coef)
        self.controller = VelocityController(self.drone.mass, self._inertia_at_rest(), mixer)

        h, w = self.depth_shape
        self.observation_space = spaces.Dict(
            depth=spaces.Box(0.0, 1.0, (1, h, w), np.float32), xi=spaces.Box(0.0, 1.0, (1,), np.float32)
        )
        self.action_space = spaces.Box(-1.0, 1.0, (5,), np.float32)
        self.scene: Scene | None = None

    # ----------------------------------------------------------------- model
    def _mjcf(self) -> str:
        body, equality, actuators = drone_mjcf(self.drone, fixed=self.fixed)
        h, w = self.depth_shape
        return f"""
<mujoco model="squeeze_drone">
  <compiler angle="radian"/>
  <option timestep="{self.timestep}" integrator="implicitfast"/>
  <visual>
    <global offwidth="{max(w, 848)}" offheight="{max(h, 480)}"/>
    <map znear="0.01" zfar="{2 * self.max_depth}"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>
  <statistic extent="8" center="6 0 1.3"/>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.3 0.3 0.32" rgb2="0.4 0.4 0.42" width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="12 4"/>
  </asset>
  <worldbody>
    <light pos="3 0 2.4" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <light pos="9 0 2.4" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    {scene_mjcf(self.scene_params)}
    {body}
  </worldbody>
  <equality>{equality}</equality>
  <actuator>{actuators}</actuator>
</mujoco>"""

    def _ids(self) -> None:
        m = self.model
        self._body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "drone")
        self._sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"rotor_{n}") for n in ARM_NAMES]
        self._thrust = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"thrust_{n}") for n in ARM_NAMES]
        self._squeeze = -1 if self.fixed else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "squeeze")
        self._arm_qpos = -1 if self.fixed else int(m.jnt_qposadr[mujoco.mj_name2id(
            m, mujoco.mjtObj.mjOBJ_JOINT, "arm_fl")])
        drone_bodies = {b for b in range(m.nbody) if self._is_drone_body(b)}
        self.drone_geoms = np.array([m.geom_bodyid[g] in drone_bodies for g in range(m.ngeom)])

    def _is_drone_body(self, b: int) -> bool:
        while b > 0:
            if b == self._body:
                return True
            b = int(self.model.body_parentid[b])
        return False

    def _inertia_at_rest(self) -> np.ndarray:
        """Composite inertia diagonal about the centre of mass at xi = 0, in the body frame."""
        mujoco.mj_forward(self.model, self.data)
        m, d = self.model, self.data
        com = d.subtree_com[self._body]
        rot = d.xmat[self._body].reshape(3, 3)
        total = np.zeros((3, 3))
        for b in range(m.nbody):
            if not self._is_drone_body(b):
                continue
            r_i = d.ximat[b].reshape(3, 3)
            inertia = r_i @ np.diag(m.body_inertia[b]) @ r_i.T
            off = d.xipos[b] - com
            total += inertia + m.body_mass[b] * (off @ off * np.eye(3) - np.outer(off, off))
        return np.diag(rot.T @ total @ rot).copy()

    # ----------------------------------------------------------------- state
    @property
    def xi(self) -> float:
        """Measured squeeze angle (rad)."""
        return 0.0 if self.fixed else float(self.data.qpos[self._arm_qpos])

    @property
    def xi_normalised(self) -> float:
        """Measured squeeze angle as the observation gives it: 0 = X, 1 = H."""
        return min(max(self.xi / self.drone.xi_max, 0.0), 1.0)

    def width_m(self) -> float:
        """Current lateral width (m) of the drone's collision geometry, measured from the geoms."""
        d = self.data
        axis = d.xmat[self._body].reshape(3, 3)[:, 1]  # body y axis in world
        lo, hi = np.inf, -np.inf
        for g in np.flatnonzero(self.drone_geoms):
            c = float(d.geom_xpos[g] @ axis)
            reach = _support(self.model.geom_type[g], self.model.geom_size[g], d.geom_xmat[g].reshape(3, 3), axis)
            lo, hi = min(lo, c - reach), max(hi, c + reach)
        return float(hi - lo)

    def rotor_xy(self) -> np.ndarray:
        """Rotor positions (4, 2) in the body frame relative to the centre of mass."""
        d = self.data
        rot = d.xmat[self._body].reshape(3, 3)
        rel = d.site_xpos[self._sites] - d.subtree_com[self._body]
        return (rel @ rot)[:, :2]

    def _route_distance(self, pos: np.ndarray) -> float:
        person = np.array(self.scene.person_pos[:2])
        gap = np.array(self.scene.gap_center)
        if self._gap_passed:
            return float(np.linalg.norm(pos[:2] - person))
        to_gap = float(np.linalg.norm(pos - gap))
        return to_gap + float(np.linalg.norm(gap[:2] - person))

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.scene = generate_scene(self.np_random, self.scene_params)
        mujoco.mj_resetData(self.model, self.data)
        self._scene_bodies.apply(self.model, self.data, self.scene)
        self.data.qpos[0:3] = self.scene.start_pos
        yaw = self.scene.start_yaw
        self.data.qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        hover = self.drone.mass * 9.81 / 4
        self.data.act[:] = 0.0
        self.data.act[: len(self._thrust)] = hover  # motors spinning at hover
        self.data.ctrl[self._thrust] = hover
        mujoco.mj_forward(self.model, self.data)
        self.controller.reset()
        self._xi_cmd = 0.0
        self._gap_passed = False
        self._prev_dist = self._route_distance(self.data.qpos[0:3].copy())
        return self._obs(), self._info(collision=False, success=False, out=False, terms=(0.0, 0.0, 0.0))

    def step(self, action):
        if self.scene is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(5), -1.0, 1.0)
        command = a[:4] * self.act_scale
        xi_target = 0.0 if self.fixed else (a[4] + 1.0) * 0.5 * self.drone.xi_max
        m, d = self.model, self.data
        max_dxi = self.drone.servo_speed * self.timestep
        control_dt = self.timestep * self.control_every
        collision = False
        for k in range(self.n_substeps):
            if not self.fixed:
                self._xi_cmd += float(np.clip(xi_target - self._xi_cmd, -max_dxi, max_dxi))
                d.ctrl[self._squeeze] = self._xi_cmd
            if k % self.control_every == 0:
                rot = d.xmat[self._body].reshape(3, 3)
                rotor_xy = self.rotor_xy()  # measured once: allocation and interference both use it
                eff = interference_factor(self.drone, rotor_xy)
                thrust = self.controller.compute(command, d.qvel[0:3], rot, d.qvel[3:6], rotor_xy, control_dt, eff)
                d.ctrl[self._thrust] = thrust * eff
            mujoco.mj_step(m, d)
            if d.ncon and self._touches_drone():
                collision = True
                break
        pos = d.qpos[0:3].copy()
        sp = self.scene_params
        if not self._gap_passed and pos[0] > sp.wall_x + sp.wall_half_thickness + 0.25 and not collision:
            self._gap_passed = True
        dist = self._route_distance(pos)
        progress = self.progress_weight * (self._prev_dist - dist)
        self._prev_dist = dist
        person = np.array(self.scene.person_pos[:2])
        success = (not collision) and float(np.linalg.norm(pos[:2] - person)) < self.success_radius
        out = bool(pos[0] < -0.5 or pos[0] > sp.length + 0.5 or pos[2] > sp.height + 0.5 or pos[2] < -0.5)
        terms = (progress, self.success_bonus if success else 0.0, -self.collision_penalty if collision else 0.0)
        reward = float(sum(terms))
        terminated = bool(collision or success or out)
        return self._obs(), reward, terminated, False, self._info(collision, success, out, terms)

    def _touches_drone(self) -> bool:
        geoms = self.data.contact.geom[: self.data.ncon]
        return bool(self.drone_geoms[geoms].any())

    def _obs(self) -> dict:
        xi = np.array([self.xi_normalised], dtype=np.float32)
        return {"depth": self._camera.render(self.data), "xi": xi}

    def _info(self, collision: bool, success: bool, out: bool, terms) -> dict:
        pos = self.data.qpos[0:3]
        return {
            "is_success": bool(success),
            "gap_passed": bool(self._gap_passed),
            "collision": bool(collision),
            "out_of_bounds": bool(out),
            "xi": self.xi_normalised,
            "xi_rad": self.xi,
            "width_m": 2.0 * self.drone.half_width(max(self.xi, 0.0)),
            "distance_to_person": float(np.linalg.norm(pos[:2] - np.array(self.scene.person_pos[:2]))),
            "reward_progress": float(terms[0]),
            "reward_success": float(terms[1]),
            "reward_collision": float(terms[2]),
        }

    def render(self):
        if self._chase is None:
            return None
        return self._chase.render(self.data)

    def close(self):
        for cam in (self._camera, self._chase):
            if cam is not None:
                cam.close()
        self._chase = None


def _range(v) -> tuple[float, float]:
    if isinstance(v, int | float):
        return (float(v), float(v))
    lo, hi = (float(x) for x in v)
    if not 0.05 <= lo <= hi:
        raise ValueError(f"a gap size range needs 0.05 <= min <= max, got {v!r}")
    return (lo, hi)


def _support(gtype: int, size: np.ndarray, rot: np.ndarray, axis: np.ndarray) -> float:
    """Half extent of a geom along a unit world axis."""
    local = rot.T @ axis
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        return float(np.abs(local) @ size)
    if gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        return float(size[0])
    along = abs(float(local[2]))
    radial = math.sqrt(max(0.0, 1.0 - along * along))
    if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return float(size[0] + size[1] * along)
    if gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return float(size[0] * radial + size[1] * along)
    raise ValueError(f"width measurement does not support geom type {gtype}")
