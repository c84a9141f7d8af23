"""`mac/SqueezeDrone-v0`: a squeezable quadrotor flies down a hallway, through a narrow gap, to a person."""

from __future__ import annotations

import math
from dataclasses import replace

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from common.sim.camera import DEFAULT_DEPTH_SHAPE, ChaseCamera, DepthCamera, corrupt_depth
from common.sim.controller import Mixer, VelocityController
from common.sim.drone import ARM_NAMES, ROTOR_SPIN, DroneParams, drone_mjcf, interference_factor
from common.sim.energy import hover_power, rotor_power
from common.sim.registration import MORPHOLOGIES, OBS_MODES  # noqa: F401 (re-exported)
from common.sim.scene import Scene, SceneBodies, SceneParams, generate_scene, scene_mjcf

START_MODES = ("normal", "before_wall", "after_wall")
# Privileged state vector (obs_mode="state", `privileged_state()`); every entry is O(1).
STATE_FIELDS = (
    "gap_dx", "gap_dy", "gap_dz",  # gap centre relative to the drone, body-yaw frame, / 5 m
    "person_dx", "person_dy",  # person relative to the drone, body-yaw frame, / 5 m
    "vx", "vy", "vz",  # body-yaw-frame velocity / 2 m/s
    "roll", "pitch", "yaw", "yaw_rate",  # rad, rad, rad, rad/s
    "xi",  # normalised squeeze angle
    "past_wall",  # 1 once the centre of mass is past the wall plane
    "hall_y", "hall_z",  # position in the hallway: y / half width, z / height
    "prev_vx", "prev_vy", "prev_vz", "prev_yaw_rate", "prev_squeeze",  # the previous action
)
STATE_DIM = len(STATE_FIELDS)  # the base state; `state_dim(state_gap=True)` adds GAP_FIELDS
# Opt-in (`state_gap=True`): the gap's size, appended after STATE_FIELDS (earlier indices unchanged).
GAP_FIELDS = ("gap_w", "gap_h")  # gap width and height / 1 m
STATE_BOUND = 10.0  # every state entry is clipped to [-STATE_BOUND, STATE_BOUND]
# Proprioception a real drone has without vision (odometry / IMU and its own last command), an
# optional extra of the depth observation (`proprio=True`); a departure from the paper's input.
PROPRIO_FIELDS = ("vx", "vy", "vz", "roll", "pitch", "prev_vx", "prev_vy", "prev_vz", "prev_yaw_rate", "prev_squeeze")
PROPRIO_INDEX = tuple(STATE_FIELDS.index(f) for f in PROPRIO_FIELDS)
SQUEEZED_XI = 0.5  # `time_squeezed_s` counts the time with normalised xi above this
HIT_KINDS = ("wall", "gap_edge", "obstacle", "floor", "ceiling", "side_wall")
_GAP_EDGE_M = 0.08  # a wall contact within this distance of the gap's opening is a gap-edge hit


def body_width_m(morphology: str, drone: DroneParams | None = None) -> float:
    """The narrowest lateral width (m, prop tip to prop tip) the body can take: the X width for "fixed", the H width
    for "fixed-h" and "squeezable" (0.47 m and 0.246 m with the default drone). A gap's slack per side is
    (gap width - this) / 2."""
    if morphology not in MORPHOLOGIES:
        raise ValueError(f"morphology must be one of {MORPHOLOGIES}, got {morphology!r}")
    p = drone or DroneParams()
    return 2.0 * p.half_width(0.0 if morphology == "fixed" else p.xi_max)


def state_dim(state_gap: bool = False) -> int:
    """Size of the privileged state: STATE_DIM, plus len(GAP_FIELDS) with `state_gap`."""
    return STATE_DIM + (len(GAP_FIELDS) if state_gap else 0)


def state_fields(state_gap: bool = False) -> tuple[str, ...]:
    """Names of the privileged state's entries, in order."""
    return STATE_FIELDS + (GAP_FIELDS if state_gap else ())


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
    `obs_mode="depth"` (default, the paper's input): `Dict(depth=Box(0, 1, (1, H, W), float32),
    xi=Box(0, 1, (1,), float32))`. `depth` is the forward depth camera (87 x 58 degree field of view
    like a RealSense at 848 x 480), distance / `max_depth` clipped to [0, 1]; the drone's own geoms
    are invisible to it. `xi` is the measured squeeze angle normalised by xi_max (0 = X, 1 = H).
    `obs_mode="state"`: `Box(-10, 10, (STATE_DIM,), float32)`, the privileged state
    (`STATE_FIELDS`: the gap and the person relative to the drone, velocity, attitude, xi, the
    previous action); nothing is rendered, so a step costs well under a millisecond.
    `state_gap=True` appends `GAP_FIELDS` (the gap's width and height / 1 m) to the state, so a policy
    sees how narrow the gap is (`state_dim(True)` entries; off by default, so committed state
    policies keep their input).
    `privileged_state()` gives the same vector in either mode (for an asymmetric critic or a teacher).
    `proprio=True` adds `proprio` to the depth observation: `PROPRIO_FIELDS` (body-yaw velocity,
    roll, pitch, the previous action), what odometry and the drone's own command tell without vision.

    ## Rewards
    - `reward_progress`: `progress_weight` x decrease of the route distance to the person. The
      route distance is a function of position only (a potential, so no loop earns anything): before
      the wall plane it is the distance to the gap centre plus the gap-to-person distance, past the
      wall plane the horizontal distance to the person. Both agree at the gap centre, so flying the
      route through the gap at constant speed never earns a negative term.
    - `reward_success`: `success_bonus` on reaching the person.
    - `reward_collision`: `-collision_penalty` on any contact with the scene.
    - `reward_gap`: `gap_bonus` once, when the whole drone is through the gap (0 in the paper).
    - `reward_time`: `-time_penalty` every step (0 in the paper): stalling is not free.
    - `reward_squeeze`: `-squeeze_cost` x normalised xi every step (0 by default): being squeezed
      costs something, so *when* to squeeze becomes a decision.
    - `reward_heading`: `-heading_penalty` x |yaw| every step (0 in the paper): keep facing down
      the hallway (the depth camera looks forward).
    - `reward_energy`: `-w` x (P - P_X) / P_X every step (0 by default and in the paper), P the
      step's mean rotor power (`power_w`), P_X the hover power in X (`hover_power_w`): `energy_weight`
      is reward per env step per unit of relative excess power, so hovering in X costs nothing,
      hovering in H about 0.24 w a step and, below hover power (descending), the term is a small gain.
      (P - P_X) / P_X lies in [-1, `energy.max_relative_excess`] (3.77 with the default drone). `w`
      ramps linearly from 0 to `energy_weight` over the first `energy_ramp_steps` env steps of this
      env instance (counted from its creation, across episodes; 0: no ramp; an actor of a resumed or
      restarted run adds the run's steps per env before it, `count_earlier_steps`).
    `lateral_weight` k >= 1 (1 in the paper's rules) shapes the approach as a funnel: before the
    wall the distance to the gap centre is sqrt(dx^2 + k^2 (dy^2 + dz^2)), so lining up with the
    gap pays k times more than closing in, and the two branches still agree at the gap centre.
    Each term is in `info`; they sum to the reward.

    ## Starting state
    `reset(options={"start": "normal"})` (default): near the hallway's start. With
    `start_curriculum = f`, a fraction f of resets without an explicit start begin "before_wall"
    (0.7-3.5 m before the wall on the straight line to the gap, partway aligned with it) or
    "after_wall" (past the wall, on the way to the person), drawn collision free. Evaluation should
    use the normal start.

    ## Episode end
    Terminates on contact with the scene (collision; `info["hit"]` names what was touched: one of
    `HIT_KINDS`), on reaching the person (horizontal distance below `success_radius`), or on leaving
    the hallway (`out_of_bounds`, a failure). Truncation at 1 000 steps is left to `TimeLimit`
    (`gymnasium.make` adds it).

    ## Info
    `is_success`, `gap_passed` (true once every collision geom of the drone is past the wall's far
    face), `collision`, `hit`, `out_of_bounds`, `outcome` ("success" | "collision" |
    "out_of_bounds" | None while flying), `xi` (normalised), `xi_rad`, `width_m` (current lateral
    width from the arm geometry; `width_m()` measures it from the collision geoms),
    `distance_to_person`, `distance_to_wall` (wall plane minus x of the centre of mass), and the
    `reward_*` terms.
    Energy (`common.sim.energy`: momentum theory, P = sum T_i^1.5 / (sqrt(2 rho A) FM), T_i the thrust
    each rotor produces before the interference loss, so squeezed flight with overlapping props costs
    more): `power_w` the mean electrical power over this env step, `step_s` the step's duration (one
    policy period, shorter on a step that ends in a collision), `energy_j` the energy since reset
    (integrated over physics steps, so it equals the sum of `power_w` x `step_s`), `time_squeezed_s`
    the time since reset with normalised xi above `SQUEEZED_XI` (also per physics step), and
    `hover_power_w` (the X hover power, the energy term's reference).

    ## Robustness (evaluation without retraining; all off by default)
    `depth_noise` (m): Gaussian noise of this standard deviation on every depth pixel; `pixel_dropout`: this
    fraction of the depth pixels read as far (`camera.DROPOUT_DEPTH`), like pixels without a return. Both corrupt
    the depth observation only (not `render_depth()`) and draw from a generator seeded at every reset from the
    episode's generator, after the scene: `reset(seed=s)` gives the same scene as without them and the same
    faults every time. `gap_lateral` (|y| of the gap centre at most, or a (min, max) range of |y|: (0.8, 1.0) puts
    every gap beyond the default 0.8) and `gap_z` (a height or a (min, max) range of the gap centre's height)
    move the gap; a scene drawn with a range of |y| has the start pose and the person of the same seed's default
    scene (its obstacles are placed along the new route).

    ## Arguments
    `morphology` ("squeezable" | "fixed": welded at X | "fixed-h": welded at H), `obs_mode`
    ("depth" | "state"), `proprio`, `depth_shape` (H, W; (480, 848) reproduces the paper), `max_depth`,
    `policy_hz`, `control_hz`, `timestep`, `max_speed_xy`, `max_speed_z`, `max_yaw_rate`,
    `progress_weight`, `success_bonus`, `collision_penalty`, `gap_bonus`, `time_penalty`,
    `squeeze_cost`, `heading_penalty`, `energy_weight`, `energy_ramp_steps`, `lateral_weight`,
    `success_radius`, `start_curriculum`, `state_gap`,
    `gap_width` / `gap_height` (a size or a (min, max) range; None keeps `scene`'s), `gap_lateral`, `gap_z`,
    `depth_noise`, `pixel_dropout` (see "Robustness"),
    `interference_loss` (None keeps `drone`'s), `drone` (DroneParams), `scene` (SceneParams),
    `render_mode` ("rgb_array" for a chase camera).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        morphology: str = "squeezable",
        obs_mode: str = "depth",
        proprio: bool = False,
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
        gap_bonus: float = 0.0,
        time_penalty: float = 0.0,
        squeeze_cost: float = 0.0,
        lateral_weight: float = 1.0,
        heading_penalty: float = 0.0,
        energy_weight: float = 0.0,
        energy_ramp_steps: int = 0,
        success_radius: float = 0.8,
        start_curriculum: float = 0.0,
        state_gap: bool = False,
        gap_width: float | tuple[float, float] | None = None,
        gap_height: float | tuple[float, float] | None = None,
        gap_lateral: float | tuple[float, float] | None = None,
        gap_z: float | tuple[float, float] | None = None,
        depth_noise: float = 0.0,
        pixel_dropout: float = 0.0,
        interference_loss: float | None = None,
        drone: DroneParams | None = None,
        scene: SceneParams | None = None,
        render_mode: str | None = None,
    ):
        if morphology not in MORPHOLOGIES:
            raise ValueError(f"morphology must be one of {MORPHOLOGIES}, got {morphology!r}")
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if not 0.0 <= start_curriculum <= 1.0:
            raise ValueError(f"start_curriculum must be in [0, 1], got {start_curriculum!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.morphology = morphology
        self.fixed = morphology != "squeezable"
        self.obs_mode = obs_mode
        self.proprio = bool(proprio)
        self.state_gap = bool(state_gap)
        self.drone = drone or DroneParams()
        if interference_loss is not None:
            self.drone = replace(self.drone, interference_loss=float(interference_loss))
        self.fixed_xi = self.drone.xi_max if morphology == "fixed-h" else 0.0
        sp = scene or SceneParams()
        if gap_width is not None:
            sp = replace(sp, gap_width=_range(gap_width))
        if gap_height is not None:
            sp = replace(sp, gap_height=_range(gap_height))
        if gap_lateral is not None:
            sp = _with_gap_lateral(sp, gap_lateral)
        if gap_z is not None:
            sp = _with_gap_z(sp, gap_z)
        self.scene_params = sp
        if not 0.0 <= depth_noise < math.inf:
            raise ValueError(f"depth_noise is a standard deviation in metres (>= 0), got {depth_noise!r}")
        if not 0.0 <= pixel_dropout < 1.0:
            raise ValueError(f"pixel_dropout is a fraction of the pixels in [0, 1), got {pixel_dropout!r}")
        if obs_mode == "state" and (depth_noise or pixel_dropout):
            raise ValueError("depth_noise and pixel_dropout corrupt the depth observation, and obs_mode='state' "
                             "renders none: use obs_mode='depth' or leave them at 0")
        self.depth_noise = float(depth_noise)
        self.pixel_dropout = float(pixel_dropout)
        self._depth_rng: np.random.Generator | None = None  # the depth faults' generator, seeded at each reset
        self.depth_shape = (int(depth_shape[0]), int(depth_shape[1]))
        self.max_depth = float(max_depth)
        self.timestep = float(timestep)
        self.n_substeps = max(1, round(1.0 / (policy_hz * timestep)))
        self.control_every = max(1, round(1.0 / (control_hz * timestep)))
        self.act_scale = np.array([max_speed_xy, max_speed_xy, max_speed_z, max_yaw_rate])
        self.progress_weight = float(progress_weight)
        self.success_bonus = float(success_bonus)
        self.collision_penalty = float(collision_penalty)
        self.gap_bonus = float(gap_bonus)
        self.time_penalty = float(time_penalty)
        self.squeeze_cost = float(squeeze_cost)
        if lateral_weight < 1.0:
            raise ValueError(f"lateral_weight must be >= 1, got {lateral_weight!r}")
        self.lateral_weight = float(lateral_weight)
        self.heading_penalty = float(heading_penalty)
        if energy_ramp_steps < 0:
            raise ValueError(f"energy_ramp_steps must be >= 0, got {energy_ramp_steps!r}")
        self.energy_weight = float(energy_weight)
        self.energy_ramp_steps = int(energy_ramp_steps)
        self.hover_power_w = hover_power(self.drone, 0.0)
        self.total_steps = 0  # env steps since creation (the energy weight's ramp)
        self.success_radius = float(success_radius)
        self.start_curriculum = float(start_curriculum)
        self.render_mode = render_mode

        self.model = mujoco.MjModel.from_xml_string(self._mjcf())
        self.data = mujoco.MjData(self.model)
        self._ids()
        self._scene_bodies = SceneBodies(self.model, self.scene_params)
        self._camera = DepthCamera(self.model, self.depth_shape, self.max_depth) if obs_mode == "depth" else None
        self._chase = ChaseCamera(self.model) if render_mode == "rgb_array" else None
        mixer = Mixer(self.drone.max_thrust, ROTOR_SPIN, self.drone.yaw_coef)
        self.controller = VelocityController(self.drone.mass, self._inertia_at_rest(), mixer)

        h, w = self.depth_shape
        if obs_mode == "depth":
            extra = {"proprio": spaces.Box(-STATE_BOUND, STATE_BOUND, (len(PROPRIO_FIELDS),), np.float32)} \
                if self.proprio else {}
            self.observation_space = spaces.Dict(
                depth=spaces.Box(0.0, 1.0, (1, h, w), np.float32), xi=spaces.Box(0.0, 1.0, (1,), np.float32),
                **extra,
            )
        else:
            self.observation_space = spaces.Box(-STATE_BOUND, STATE_BOUND, (state_dim(self.state_gap),), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (5,), np.float32)
        self.scene: Scene | None = None
        self._prev_action = np.zeros(5, np.float32)
        self._eff = 1.0  # interference factor of the last control step
        self.energy_j = 0.0
        self.time_squeezed_s = 0.0

    # ----------------------------------------------------------------- model
    def _mjcf(self) -> str:
        body, equality, actuators = drone_mjcf(self.drone, fixed=self.fixed, fixed_xi=self.fixed_xi)
        h, w = self.depth_shape
        return f"""
<mujoco model="squeeze_drone">
  <compiler angle="radian"/>
  <option timestep="{self.timestep}" integrator="implicitfast"/>
  <visual>
    <global offwidth="{max(w, 848)}" offheight="{max(h, 480)}"/>
    <map znear="0.01" zfar="{2 * self.max_depth}"/>
    <!-- Depth needs no multisampling (the same pixels, a 15 % cheaper render); chase videos keep 4x. -->
    <quality shadowsize="0" offsamples="{4 if self.render_mode == "rgb_array" else 0}"/>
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
        self._collision_geoms = [g for g in np.flatnonzero(self.drone_geoms) if m.geom_contype[g]]
        self._geom_hit_kind = [_hit_kind(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "")
                               for g in range(m.ngeom)]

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
        return self.fixed_xi if self.fixed else float(self.data.qpos[self._arm_qpos])

    @property
    def body_id(self) -> int:
        """MuJoCo id of the drone's root body."""
        return self._body

    @property
    def gap_passed(self) -> bool:
        """True once every collision geom of the drone has been past the wall's far face."""
        return self._gap_passed

    @property
    def position(self) -> np.ndarray:
        """Centre of the drone's root body in the world (copy)."""
        return self.data.qpos[0:3].copy()

    @property
    def rotation(self) -> np.ndarray:
        """Body-to-world rotation matrix (3, 3) (copy)."""
        return self.data.xmat[self._body].reshape(3, 3).copy()

    @property
    def yaw(self) -> float:
        rot = self.data.xmat[self._body].reshape(3, 3)
        return float(math.atan2(rot[1, 0], rot[0, 0]))

    def render_depth(self) -> np.ndarray:
        """The depth image (1, H, W) at the current state (in "state" mode a camera is made on first use)."""
        if self._camera is None:
            self._camera = DepthCamera(self.model, self.depth_shape, self.max_depth)
        return self._camera.render(self.data)

    def privileged_state(self, state_gap: bool | None = None) -> np.ndarray:
        """The `state_fields(state_gap)` vector (float32) of the current state; see the class docstring.
        `state_gap` None: the env's own setting (a state policy's input in any obs mode, e.g. a teacher's)."""
        gap_fields = self.state_gap if state_gap is None else bool(state_gap)
        d, sp = self.data, self.scene_params
        pos = d.qpos[0:3]
        rot = d.xmat[self._body].reshape(3, 3)
        yaw = math.atan2(rot[1, 0], rot[0, 0])
        c, s_ = math.cos(yaw), math.sin(yaw)

        def to_yaw(v):
            return c * v[0] + s_ * v[1], -s_ * v[0] + c * v[1]

        gap = np.asarray(self.scene.gap_center)
        gx, gy = to_yaw(gap[:2] - pos[:2])
        px, py = to_yaw(np.asarray(self.scene.person_pos[:2]) - pos[:2])
        vel = d.qvel[0:3]
        vx, vy = to_yaw(vel)
        roll = math.atan2(rot[2, 1], rot[2, 2])
        pitch = math.asin(max(-1.0, min(1.0, -rot[2, 0])))
        out = np.empty(state_dim(gap_fields), np.float32)
        out[:16] = (gx / 5, gy / 5, (gap[2] - pos[2]) / 5, px / 5, py / 5, vx / 2, vy / 2, vel[2] / 2,
                    roll, pitch, yaw, d.qvel[5], self.xi_normalised, float(pos[0] > sp.wall_x),
                    pos[1] / sp.half_width, pos[2] / sp.height)
        out[16:STATE_DIM] = self._prev_action
        if gap_fields:
            out[STATE_DIM:] = self.scene.gap_size  # metres / 1 m
        return np.clip(out, -STATE_BOUND, STATE_BOUND, out=out)

    def count_earlier_steps(self, steps: int) -> None:
        """Count `steps` steps made before this env instance was (a resumed or restarted run's), so the energy
        term's ramp goes on from there."""
        self.total_steps += int(steps)

    @property
    def energy_weight_now(self) -> float:
        """The energy term's weight at this point of the ramp (`energy_weight` once it is over)."""
        if self.energy_ramp_steps <= 0:
            return self.energy_weight
        return self.energy_weight * min(1.0, self.total_steps / self.energy_ramp_steps)

    def rotor_power_w(self) -> float:
        """Electrical power (W) of the rotors now: their thrust (the motors' state) before the interference loss."""
        return rotor_power(self.drone, self.data.act[: len(self._thrust)] / self._eff)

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

    def route_distance(self, pos: np.ndarray) -> float:
        """Distance to the person along the route (through the gap centre); a function of position only."""
        person = np.array(self.scene.person_pos[:2])
        gap = np.array(self.scene.gap_center)
        if pos[0] > self.scene_params.wall_x:
            return float(np.linalg.norm(pos[:2] - person))
        rel = pos - gap
        k = self.lateral_weight  # > 1: a funnel, lateral offset from the gap's axis counts k times
        to_gap = math.sqrt(rel[0] ** 2 + k * k * (rel[1] ** 2 + rel[2] ** 2))
        return to_gap + float(np.linalg.norm(gap[:2] - person))

    def _drone_rear_x(self) -> float:
        """Smallest world x reached by any collision geom of the drone."""
        d = self.data
        axis = np.array([1.0, 0.0, 0.0])
        lo = np.inf
        for g in self._collision_geoms:
            reach = _support(self.model.geom_type[g], self.model.geom_size[g], d.geom_xmat[g].reshape(3, 3), axis)
            lo = min(lo, float(d.geom_xpos[g][0]) - reach)
        return lo

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("start")
        if start is None:
            start = "normal"
            if self.start_curriculum > 0 and self.np_random.random() < self.start_curriculum:
                start = "before_wall" if self.np_random.random() < 0.5 else "after_wall"
        if start not in START_MODES:
            raise ValueError(f"options['start'] must be one of {START_MODES}, got {start!r}")
        self.scene = generate_scene(self.np_random, self.scene_params)
        mujoco.mj_resetData(self.model, self.data)
        self._scene_bodies.apply(self.model, self.data, self.scene)
        self.start_mode = start
        xi0 = 0.0
        for _ in range(50):  # curriculum starts: redraw until the drone touches nothing
            pos, yaw, xi0 = self._start_pose(start)
            self._place(pos, yaw, xi0)
            if not (self.data.ncon and self._touches_drone()):
                break
        else:
            start = self.start_mode = "normal"
            pos, yaw, xi0 = self._start_pose(start)
            self._place(pos, yaw, xi0)
        self.controller.reset()
        self._eff = 1.0
        self.energy_j = 0.0
        self.time_squeezed_s = 0.0
        self._xi_cmd = xi0
        self._prev_action = np.zeros(5, np.float32)
        self._gap_passed = self._drone_rear_x() > self.scene_params.wall_x + self.scene_params.wall_half_thickness
        self._prev_dist = self.route_distance(self.data.qpos[0:3].copy())
        if self.depth_noise or self.pixel_dropout:  # drawn last, and only then: without faults nothing changes
            self._depth_rng = np.random.default_rng(int(self.np_random.integers(2**63)))
        return self._obs(), self._info(False, None, False, False, (0.0,) * 8, 0.0, 0.0)

    def _start_pose(self, start: str) -> tuple[np.ndarray, float, float]:
        """(position, yaw, xi) of a start state of kind `start` (see "Starting state")."""
        sc, sp, rng = self.scene, self.scene_params, self.np_random
        if start == "normal":
            return np.array(sc.start_pos), sc.start_yaw, 0.0
        xi = 0.0 if self.fixed else float(rng.uniform(0.0, self.drone.xi_max))
        gap = np.asarray(sc.gap_center)
        if start == "before_wall":
            dist = float(rng.uniform(0.7, 3.5))
            a, b = np.asarray(sc.start_pos), gap
            t = (gap[0] - dist - a[0]) / max(b[0] - a[0], 1e-6)
            on_route = a + min(max(t, 0.0), 1.0) * (b - a)
            align = float(rng.uniform(0.0, 1.0))  # 1: exactly on the gap's axis
            pos = on_route.copy()
            pos[1:] = align * gap[1:] + (1 - align) * on_route[1:]
            pos[1:] += rng.uniform(-0.05, 0.05, 2)
            pos[0] = gap[0] - dist
        else:
            person = np.array([sc.person_pos[0], sc.person_pos[1], sp.start_z])
            lo = sp.wall_x + 0.5
            x = float(rng.uniform(lo, max(lo, person[0] - 1.5)))
            t = (x - gap[0]) / max(person[0] - gap[0], 1e-6)
            pos = gap + t * (person - gap) + np.array([0.0, *rng.uniform(-0.1, 0.1, 2)])
        yaw = float(rng.uniform(-0.2, 0.2))
        return pos, yaw, xi

    def _place(self, pos, yaw: float, xi: float) -> None:
        d = self.data
        d.qpos[0:3] = pos
        d.qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        d.qvel[:] = 0.0
        if not self.fixed:
            adr = self._arm_qpos
            n_arms = len(ARM_NAMES)
            d.qpos[adr: adr + n_arms] = xi  # the four hinges are consecutive after the free joint
            d.ctrl[self._squeeze] = xi
        hover = self.drone.mass * 9.81 / 4
        d.act[:] = 0.0
        d.act[: len(self._thrust)] = hover  # motors spinning at hover
        d.ctrl[self._thrust] = hover
        mujoco.mj_forward(self.model, d)

    def step(self, action):
        if self.scene is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(5), -1.0, 1.0)
        self._prev_action = a.astype(np.float32)
        command = a[:4] * self.act_scale
        xi_target = self.fixed_xi if self.fixed else (a[4] + 1.0) * 0.5 * self.drone.xi_max
        m, d = self.model, self.data
        max_dxi = self.drone.servo_speed * self.timestep
        control_dt = self.timestep * self.control_every
        collision = False
        hit = None
        step_energy, n_phys = 0.0, 0
        for k in range(self.n_substeps):
            if not self.fixed:
                self._xi_cmd += float(np.clip(xi_target - self._xi_cmd, -max_dxi, max_dxi))
                d.ctrl[self._squeeze] = self._xi_cmd
            if k % self.control_every == 0:
                rot = d.xmat[self._body].reshape(3, 3)
                rotor_xy = self.rotor_xy()  # measured once: allocation and interference both use it
                eff = self._eff = interference_factor(self.drone, rotor_xy)
                thrust = self.controller.compute(command, d.qvel[0:3], rot, d.qvel[3:6], rotor_xy, control_dt, eff)
                d.ctrl[self._thrust] = thrust * eff
            mujoco.mj_step(m, d)
            step_energy += self.rotor_power_w() * self.timestep
            n_phys += 1
            if self.xi_normalised > SQUEEZED_XI:
                self.time_squeezed_s += self.timestep
            if d.ncon and self._touches_drone():
                collision = True
                hit = self._hit()
                break
        pos = d.qpos[0:3].copy()
        sp = self.scene_params
        just_passed = False
        # the rear of the drone is behind its centre: measure it only once the centre is past the wall plane
        if (not self._gap_passed and not collision and pos[0] > sp.wall_x
                and self._drone_rear_x() > sp.wall_x + sp.wall_half_thickness):
            self._gap_passed = just_passed = True
        self.total_steps += 1
        self.energy_j += step_energy
        step_s = n_phys * self.timestep
        power = step_energy / step_s
        dist = self.route_distance(pos)
        progress = self.progress_weight * (self._prev_dist - dist)
        self._prev_dist = dist
        person = np.array(self.scene.person_pos[:2])
        success = (not collision) and float(np.linalg.norm(pos[:2] - person)) < self.success_radius
        out = bool(pos[0] < -0.5 or pos[0] > sp.length + 0.5 or pos[2] > sp.height + 0.5 or pos[2] < -0.5
                   or abs(pos[1]) > sp.half_width + 0.5)
        terms = (
            progress,
            self.success_bonus if success else 0.0,
            -self.collision_penalty if collision else 0.0,
            self.gap_bonus if just_passed else 0.0,
            -self.time_penalty,
            -self.squeeze_cost * self.xi_normalised,
            -self.heading_penalty * abs(self.yaw),
            -self.energy_weight_now * (power - self.hover_power_w) / self.hover_power_w,
        )
        reward = float(sum(terms))
        terminated = bool(collision or success or out)
        return self._obs(), reward, terminated, False, self._info(collision, hit, success, out, terms, power, step_s)

    def _touches_drone(self) -> bool:
        geoms = self.data.contact.geom[: self.data.ncon]
        return bool(self.drone_geoms[geoms].any())

    def _hit(self) -> str:
        """What the drone touched (one of HIT_KINDS), from the first contact that involves it."""
        d = self.data
        for i in range(d.ncon):
            g1, g2 = (int(g) for g in d.contact.geom[i])
            other = g2 if self.drone_geoms[g1] else g1 if self.drone_geoms[g2] else -1
            if other < 0:
                continue
            kind = self._geom_hit_kind[other]
            if kind == "wall" and self._near_gap_opening(d.contact.pos[i]):
                return "gap_edge"
            return kind
        return "obstacle"

    def _near_gap_opening(self, point: np.ndarray) -> bool:
        gx, gy, gz = self.scene.gap_center
        gw, gh = self.scene.gap_size
        # distance from the point (projected on the wall plane) to the opening's rectangle boundary
        dy, dz = abs(float(point[1]) - gy) - gw / 2, abs(float(point[2]) - gz) - gh / 2
        outside = math.hypot(max(dy, 0.0), max(dz, 0.0))
        inside = -max(dy, dz) if dy < 0 and dz < 0 else 0.0
        return max(outside, inside) < _GAP_EDGE_M

    def _obs(self):
        if self.obs_mode == "state":
            return self.privileged_state()
        xi = np.array([self.xi_normalised], dtype=np.float32)
        depth = self._camera.render(self.data)
        if self._depth_rng is not None:
            corrupt_depth(depth, self._depth_rng, self.depth_noise, self.pixel_dropout, self.max_depth)
        obs = {"depth": depth, "xi": xi}
        if self.proprio:
            obs["proprio"] = self.privileged_state()[list(PROPRIO_INDEX)]
        return obs

    def _info(self, collision: bool, hit: str | None, success: bool, out: bool, terms, power: float,
              step_s: float) -> dict:
        pos = self.data.qpos[0:3]
        outcome = "success" if success else "collision" if collision else "out_of_bounds" if out else None
        return {
            "is_success": bool(success),
            "gap_passed": bool(self._gap_passed),
            "collision": bool(collision),
            "hit": hit,
            "out_of_bounds": bool(out),
            "outcome": outcome,
            "distance_to_wall": float(self.scene_params.wall_x - pos[0]),
            "xi": self.xi_normalised,
            "xi_rad": self.xi,
            "width_m": 2.0 * self.drone.half_width(max(self.xi, 0.0)),
            "distance_to_person": float(np.linalg.norm(pos[:2] - np.array(self.scene.person_pos[:2]))),
            "reward_progress": float(terms[0]),
            "reward_success": float(terms[1]),
            "reward_collision": float(terms[2]),
            "reward_gap": float(terms[3]),
            "reward_time": float(terms[4]),
            "reward_squeeze": float(terms[5]),
            "reward_heading": float(terms[6]),
            "reward_energy": float(terms[7]),
            "power_w": float(power),
            "step_s": float(step_s),
            "energy_j": float(self.energy_j),
            "time_squeezed_s": float(self.time_squeezed_s),
            "hover_power_w": float(self.hover_power_w),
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


def _hit_kind(geom_name: str) -> str:
    if geom_name.startswith("gapwall_"):
        return "wall"
    if geom_name in ("wall_left", "wall_right"):
        return "side_wall"
    if geom_name in ("floor", "ceiling"):
        return geom_name
    return "obstacle"


def _range(v) -> tuple[float, float]:
    if isinstance(v, int | float):
        return (float(v), float(v))
    lo, hi = (float(x) for x in v)
    if not 0.05 <= lo <= hi:
        raise ValueError(f"a gap size range needs 0.05 <= min <= max, got {v!r}")
    return (lo, hi)


def _with_gap_lateral(sp: SceneParams, v) -> SceneParams:
    """`sp` with the gap centre's |y| at most `v`, or in the range `v` = (min, max); the gap stays in the hallway."""
    lo, hi = (0.0, float(v)) if isinstance(v, int | float) else (float(x) for x in v)
    room = sp.half_width - sp.gap_width[1] / 2
    if not 0.0 <= lo <= hi <= room:
        raise ValueError(f"gap_lateral: |y| of the gap centre, a maximum or (min, max) with 0 <= min <= max <= "
                         f"{room:.3f} (the hallway's half width less half the widest gap), got {v!r}")
    return replace(sp, gap_lateral=hi, gap_lateral_min=lo)


def _with_gap_z(sp: SceneParams, v) -> SceneParams:
    """`sp` with the gap centre's height in `v` (a height or a (min, max) range); the gap stays in the hallway."""
    lo, hi = (float(v), float(v)) if isinstance(v, int | float) else (float(x) for x in v)
    half = sp.gap_height[1] / 2
    if not half <= lo <= hi <= sp.height - half:
        raise ValueError(f"gap_z: height of the gap centre, a value or (min, max) within [{half:.3f}, "
                         f"{sp.height - half:.3f}] (half the tallest gap from floor and ceiling), got {v!r}")
    return replace(sp, gap_z=(lo, hi))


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
