"""The task's rules: potential shaping through the gap, whole-drone gap passage, hit kinds,
curriculum starts, the fixed-h body, the privileged state mode and the optional reward terms."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import common.sim  # noqa: F401  (selects EGL before mujoco loads)
from common.sim.env import HIT_KINDS, STATE_DIM, STATE_FIELDS, SqueezeDroneEnv
from common.sim.scene import SceneParams
from common.sim.scripted import ScriptedPilot


def _drive_through_gap(env: SqueezeDroneEnv, speed: float = 1.0):
    """Teleport-free flight: the scripted pilot, squeezed, on the route; yields (info, x)."""
    pilot = ScriptedPilot(env, cruise=speed)
    for _ in range(1000):
        _, _, term, trunc, info = env.step(pilot.act())
        yield info, float(env.position[0])
        if term or trunc:
            return


@pytest.mark.parametrize("lateral_weight", [1.0, 3.0])
def test_progress_is_never_negative_when_flying_the_route_through_the_gap(lateral_weight):
    env = SqueezeDroneEnv(obs_mode="state", lateral_weight=lateral_weight)
    pos = np.array(env.reset(seed=3) and env.scene.start_pos)
    gap = np.array(env.scene.gap_center)
    person = np.array([*env.scene.person_pos[:2], gap[2]])
    # Straight segments start -> gap -> person at constant speed, sampled every 5 cm: the route
    # distance (a function of position) must fall at every sample, in particular across the wall.
    path = [pos + t * (gap - pos) for t in np.linspace(0, 1, 120)] + \
           [gap + t * (person - gap) for t in np.linspace(0, 1, 100)[1:]]
    dists = [env.route_distance(p) for p in path]
    steps = np.diff(dists)
    assert (steps < 1e-9).all(), f"route distance rose by {steps.max():.4f} m"
    # Just before and just after the wall plane, the two branches of the route agree.
    eps = np.array([1e-4, 0, 0])
    assert abs(env.route_distance(gap - eps) - env.route_distance(gap + eps)) < 1e-3
    env.close()


def test_gap_passed_only_once_the_whole_drone_is_through():
    env = SqueezeDroneEnv(obs_mode="state")
    env.reset(seed=11)
    sp = env.scene_params
    far_face = sp.wall_x + sp.wall_half_thickness
    saw_centre_past_but_not_passed = False
    for info, x in _drive_through_gap(env, speed=0.8):
        if not info["gap_passed"] and x > far_face:
            saw_centre_past_but_not_passed = True  # rear props still in the gap
        if info["gap_passed"]:
            assert env._drone_rear_x() > far_face
            break
    assert saw_centre_past_but_not_passed and info["gap_passed"]
    env.close()


def test_gap_bonus_is_paid_once_and_terms_sum():
    env = SqueezeDroneEnv(obs_mode="state", gap_bonus=30.0, time_penalty=0.2, squeeze_cost=0.1, heading_penalty=0.5)
    env.reset(seed=11)
    paid, total_terms, total = 0, 0.0, 0.0
    pilot = ScriptedPilot(env)
    for _ in range(1000):
        _, r, term, trunc, info = env.step(pilot.act())
        paid += info["reward_gap"] == 30.0
        assert info["reward_time"] == -0.2
        assert info["reward_squeeze"] == pytest.approx(-0.1 * info["xi"])
        assert info["reward_heading"] == pytest.approx(-0.5 * abs(env.yaw))
        total += r
        total_terms += sum(v for k, v in info.items() if k.startswith("reward_"))
        if term or trunc:
            break
    assert paid == 1 and info["is_success"] and total == pytest.approx(total_terms)
    env.close()


@pytest.mark.parametrize(("offset_y", "squeeze", "kind"),
                         [(0.6, -1, "wall"), (0.2, 1, "gap_edge"), (None, -1, "side_wall")])
def test_hit_names_what_was_touched(offset_y, squeeze, kind):
    env = SqueezeDroneEnv(obs_mode="state", scene=SceneParams(obstacles_before=(0, 0)))
    env.reset(seed=5)
    gy, gz = env.scene.gap_center[1:]
    info = {}
    for _ in range(400):
        p = env.position
        if offset_y is None:
            a = np.array([0.0, 1.0, (gz - p[2]), 0, squeeze])
        else:
            ty = gy + (offset_y if gy < 0 else -offset_y)
            a = np.array([0.4, 2.0 * (ty - p[1]), 2.0 * (gz - p[2]), 0, squeeze])
        _, _, term, _, info = env.step(np.clip(a, -1, 1).astype(np.float32))
        if term:
            break
    assert info["collision"] and info["hit"] == kind and info["outcome"] == "collision"
    assert kind in HIT_KINDS
    env.close()


def test_floor_hit_and_leaving_the_hallway_is_a_failure():
    env = SqueezeDroneEnv(obs_mode="state", scene=SceneParams(obstacles_before=(0, 0)))
    env.reset(seed=2)
    for _ in range(200):
        _, _, term, _, info = env.step(np.array([0, 0, -1, 0, -1], np.float32))
        if term:
            break
    assert info["hit"] == "floor"
    env.reset(seed=2)
    for _ in range(200):  # backwards out of the open end of the hallway
        _, _, term, _, info = env.step(np.array([-1, 0, 0, 0, -1], np.float32))
        if term:
            break
    assert info["out_of_bounds"] and info["outcome"] == "out_of_bounds" and not info["is_success"]
    env.close()


@pytest.mark.parametrize("start", ["before_wall", "after_wall"])
def test_curriculum_starts_are_collision_free_and_set_the_route_state(start):
    env = SqueezeDroneEnv(obs_mode="state")
    sp = env.scene_params
    for seed in range(40):
        obs, info = env.reset(seed=seed, options={"start": start})
        assert env.start_mode == start
        assert not (env.data.ncon and env._touches_drone())
        x = env.position[0]
        if start == "before_wall":
            assert sp.wall_x - 3.6 < x < sp.wall_x - 0.6 and not info["gap_passed"]
        else:
            assert x > sp.wall_x + 0.4 and info["gap_passed"]
            assert env.route_distance(env.position) == pytest.approx(info["distance_to_person"], abs=1e-6)
        # hovering one step from there touches nothing either
        _, _, term, _, info = env.step(np.array([0, 0, 0, 0, 0], np.float32))
        assert not info["collision"]
        assert obs[STATE_FIELDS.index("past_wall")] == float(x > sp.wall_x)
    env.close()


def test_curriculum_fraction_and_normal_start_by_default():
    starts = []
    env = SqueezeDroneEnv(obs_mode="state", start_curriculum=0.5)
    for seed in range(60):
        env.reset(seed=seed)
        starts.append(env.start_mode)
    assert 15 < starts.count("normal") < 45 and "before_wall" in starts and "after_wall" in starts
    env.reset(seed=0, options={"start": "normal"})
    assert env.start_mode == "normal"
    env.close()


def test_fixed_h_is_welded_narrow():
    env = SqueezeDroneEnv(morphology="fixed-h", obs_mode="state")
    env.reset(seed=0)
    w = env.width_m()
    for _ in range(20):
        env.step(np.array([0, 0, 0, 0, -1], np.float32))  # the squeeze action is ignored
    assert w == pytest.approx(0.246, abs=0.01) and env.width_m() == pytest.approx(w, abs=1e-6)
    assert env.xi_normalised == pytest.approx(1.0)
    env.close()


def test_state_mode_follows_the_gymnasium_api_and_renders_nothing():
    env = gym.make("mac/SqueezeDrone-v0", obs_mode="state")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (STATE_DIM,) and env.unwrapped._camera is None
    np.testing.assert_array_equal(obs, env.unwrapped.privileged_state())
    a = np.array([0.1, 0.2, 0.3, 0.4, 0.5], np.float32)
    obs, *_ = env.step(a)
    np.testing.assert_allclose(obs[-5:], a)  # the previous action is part of the state
    assert env.unwrapped.render_depth().shape == (1, 64, 112)  # a camera on demand
    env.close()


def test_caller_scene_params_are_kept():
    env = SqueezeDroneEnv(obs_mode="state", scene=SceneParams(gap_width=(0.6, 0.7)))
    assert env.scene_params.gap_width == (0.6, 0.7)
    env2 = SqueezeDroneEnv(obs_mode="state", scene=SceneParams(gap_width=(0.6, 0.7)), gap_width=0.4)
    assert env2.scene_params.gap_width == (0.4, 0.4)
    env.close()
    env2.close()


def test_funnel_pays_more_for_lining_up_than_for_closing_in():
    env = SqueezeDroneEnv(obs_mode="state", lateral_weight=3.0)
    env.reset(seed=4)
    g = np.array(env.scene.gap_center)
    p = g + np.array([-2.0, 0.5, 0.0])
    closer = env.route_distance(p) - env.route_distance(p + [0.1, 0, 0])
    aligned = env.route_distance(p) - env.route_distance(p + [0, -0.1, 0])
    assert aligned > 2 * closer > 0  # with k = 1 lining up would pay less than closing in here
    env.close()


def test_proprio_adds_velocity_attitude_and_previous_action_to_the_depth_obs():
    from common.nets.vae import DepthEncoder
    from common.sim.env import PROPRIO_FIELDS, PROPRIO_INDEX

    env = gym.make("mac/SqueezeDrone-v0", proprio=True)
    check_env(env.unwrapped, skip_render_check=True)
    env.reset(seed=0)
    a = np.array([0.5, 0.0, 0.2, 0.0, 1.0], np.float32)
    for _ in range(5):
        obs, *_ = env.step(a)
    assert obs["proprio"].shape == (len(PROPRIO_FIELDS),)
    np.testing.assert_allclose(obs["proprio"], env.unwrapped.privileged_state()[list(PROPRIO_INDEX)])
    np.testing.assert_allclose(obs["proprio"][-5:], a)
    assert obs["proprio"][0] > 0.05  # moving forward, in units of 2 m/s
    x = DepthEncoder.load().policy_obs([obs, obs])
    assert x.shape == (2, 64 + 1 + len(PROPRIO_FIELDS))
    env.close()
