"""Env invariants: check_env, geometry, shape, termination, determinism, reward terms."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import common.sim  # noqa: F401  (selects EGL before mujoco loads)
from common.sim.drone import WIDTH_RATIO
from common.sim.env import SqueezeDroneEnv
from common.sim.scripted import ScriptedPilot

HOVER = np.array([0, 0, 0, 0, -1], dtype=np.float32)


@pytest.fixture(scope="module")
def env():
    e = SqueezeDroneEnv()
    yield e
    e.close()


@pytest.mark.parametrize("morphology", ["squeezable", "fixed"])
def test_check_env(morphology):
    e = gym.make("mac/SqueezeDrone-v0", morphology=morphology)
    check_env(e.unwrapped, skip_render_check=True)
    assert e.spec.max_episode_steps == 1000
    e.close()


def test_spaces(env):
    assert env.action_space.shape == (5,)
    assert env.observation_space["depth"].shape == (1, *env.depth_shape)
    obs, _ = env.reset(seed=0)
    assert obs["depth"].dtype == np.float32 and obs["depth"].shape == (1, 64, 112)
    assert 0.0 <= obs["depth"].min() and obs["depth"].max() <= 1.0
    assert obs["depth"].std() > 0.01  # the hallway is visible, not a blank frame


def test_width_ratio_from_collision_geometry(env):
    env.reset(seed=0)
    w_x = env.width_m()
    assert 0.44 <= w_x <= 0.49
    for _ in range(30):  # full stroke takes 0.45 s; 1.5 s is plenty
        _, _, term, _, info = env.step(np.array([0, 0, 0, 0, 1], dtype=np.float32))
        assert not term
    # Measure at the commanded end of stroke: hold the joint exactly at xi_max.
    import mujoco

    for name in ("fl", "fr", "rl", "rr"):
        env.data.joint(f"arm_{name}").qpos = env.drone.xi_max
    mujoco.mj_forward(env.model, env.data)
    ratio = env.width_m() / w_x
    assert ratio == pytest.approx(WIDTH_RATIO, abs=0.005)
    assert info["xi"] > 0.9 and info["width_m"] < 0.3
    assert info["width_m"] == pytest.approx(env.width_m(), abs=0.01)  # info agrees with the geoms


def test_servo_has_finite_speed(env):
    env.reset(seed=0)
    env.step(np.array([0, 0, 0, 0, 1], dtype=np.float32))  # 50 ms
    assert 0.0 < env.xi / env.drone.xi_max < 0.3


def test_fixed_drone_never_changes_shape():
    e = SqueezeDroneEnv(morphology="fixed")
    e.reset(seed=3)
    widths = []
    rng = np.random.default_rng(0)
    for _ in range(40):
        _, _, term, _, info = e.step(rng.uniform(-0.3, 0.3, 5).astype(np.float32) * [1, 1, 1, 1, 0] + [0, 0, 0, 0, 1])
        widths.append(info["width_m"])
        assert info["xi"] == 0.0
        if term:
            break
    assert max(widths) - min(widths) < 1e-6
    e.close()


def test_hover_holds_altitude(env):
    env.reset(seed=2)
    z0 = env.data.qpos[2]
    for _ in range(60):
        _, _, term, _, _ = env.step(HOVER)
        assert not term
    assert abs(env.data.qpos[2] - z0) < 0.15
    assert np.linalg.norm(env.data.qvel[:3]) < 0.05


@pytest.mark.parametrize("squeeze", [-1.0, 1.0])
def test_velocity_step_settles(env, squeeze):
    env.reset(seed=4)
    for _ in range(20):
        env.step(np.array([0, 0, 0, 0, squeeze], dtype=np.float32))
    cmd = np.array([0.5, 0.0, 0.0, 0.0, squeeze], dtype=np.float32)  # 1 m/s forward
    vx = []
    for _ in range(30):
        env.step(cmd)
        vx.append(env.data.qvel[0] * np.cos(env.scene.start_yaw) + env.data.qvel[1] * np.sin(env.scene.start_yaw))
    assert abs(vx[24] - 1.0) < 0.1  # settled ~1.2 s after the step
    assert max(vx) < 1.2


def test_flight_into_wall_is_a_collision():
    e = SqueezeDroneEnv()
    e.reset(seed=5)
    gy = e.scene.gap_center[1]
    # Fly along a line 0.6 m beside the gap: the wall is there.
    pilot_y = gy + (0.6 if gy < 0 else -0.6)
    for _ in range(400):
        a = np.array([0.5, 2.0 * (pilot_y - e.data.qpos[1]) / 2, 0, 0, -1], dtype=np.float32)
        _, r, term, _, info = e.step(np.clip(a, -1, 1))
        if term:
            break
    assert term and info["collision"] and not info["gap_passed"]
    assert info["reward_collision"] == -e.collision_penalty
    assert e.data.qpos[0] < e.scene_params.wall_x  # stopped by the wall, not elsewhere
    e.close()


def test_scripted_flight_passes_gap_and_reaches_person(env):
    pilot = ScriptedPilot(env)
    env.reset(seed=11)
    passed_at = None
    for t in range(1000):
        _, r, term, _, info = env.step(pilot.act())
        if info["gap_passed"] and passed_at is None:
            passed_at = t
            assert env.data.qpos[0] > env.scene.gap_center[0]
        if term:
            break
    assert info["is_success"] and not info["collision"]
    assert passed_at is not None and info["reward_success"] == env.success_bonus


def test_narrow_gap_needs_squeezing():
    """A 0.35 m gap: the squeezed drone (0.25 m) passes, the rigid one (0.47 m) cannot."""
    results = {}
    for morph in ("squeezable", "fixed"):
        e = SqueezeDroneEnv(morphology=morph, gap_width=0.35)
        pilot = ScriptedPilot(e, squeeze=morph == "squeezable")
        e.reset(seed=1)
        for _ in range(1000):
            _, _, term, _, info = e.step(pilot.act())
            if term:
                break
        results[morph] = info
        e.close()
    assert results["squeezable"]["gap_passed"] and results["squeezable"]["is_success"]
    assert results["fixed"]["collision"] and not results["fixed"]["gap_passed"]


def test_determinism_and_scene_randomisation():
    def rollout(seed):
        e = SqueezeDroneEnv()
        obs, _ = e.reset(seed=seed)
        rng = np.random.default_rng(7)
        frames, poses = [obs["depth"]], []
        for _ in range(15):
            obs, *_ = e.step(rng.uniform(-1, 1, 5).astype(np.float32))
            frames.append(obs["depth"])
            poses.append(e.data.qpos.copy())
        scene = e.scene
        e.close()
        return scene, np.array(frames), np.array(poses)

    s1, f1, p1 = rollout(3)
    s2, f2, p2 = rollout(3)
    s3, f3, _ = rollout(4)
    assert s1 == s2 and np.array_equal(f1, f2) and np.array_equal(p1, p2)
    assert s1 != s3 and not np.array_equal(f1[0], f3[0])


def test_reward_terms_sum_to_reward(env):
    rng = np.random.default_rng(0)
    pilot = ScriptedPilot(env)
    for seed in (0, 1):
        env.reset(seed=seed)
        for _ in range(300):
            a = pilot.act() if seed == 0 else rng.uniform(-1, 1, 5).astype(np.float32)
            _, r, term, _, info = env.step(a)
            terms = sum(v for k, v in info.items() if k.startswith("reward_"))
            assert r == pytest.approx(terms, abs=1e-9)
            if term:
                break


def test_reset_moves_geoms_without_recompiling(env):
    model = env.model
    env.reset(seed=0)
    g0 = env.scene.gap_center
    env.reset(seed=1)
    assert env.model is model and env.scene.gap_center != g0


def test_rgb_render():
    e = SqueezeDroneEnv(render_mode="rgb_array")
    e.reset(seed=0)
    frame = e.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8 and frame.std() > 1
    e.close()


def test_depth_without_multisampling_matches_the_multisampled_render():
    """Depth renders without MSAA (cheaper); the chase-camera env keeps 4x. The pixels must agree."""
    plain, msaa = SqueezeDroneEnv(), SqueezeDroneEnv(render_mode="rgb_array")
    assert plain.model.vis.quality.offsamples == 0 and msaa.model.vis.quality.offsamples == 4
    rng = np.random.default_rng(0)
    a, _ = plain.reset(seed=5)
    b, _ = msaa.reset(seed=5)
    frames = 0
    for _ in range(40):
        np.testing.assert_array_equal(a["depth"], b["depth"])
        frames += 1
        act = rng.normal(0.0, 0.3, 5).astype(np.float32)
        a, *_ = plain.step(act)
        b, *_ = msaa.step(act)
    assert frames == 40 and a["depth"].std() > 0.01
    plain.close()
    msaa.close()


def test_registered_after_import_gymnasium_alone():
    import subprocess
    import sys

    code = "import gymnasium as g; e = g.make('mac/SqueezeDrone-v0', morphology='fixed'); print(e.unwrapped.morphology)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "fixed"
