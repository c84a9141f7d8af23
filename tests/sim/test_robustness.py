"""Robustness options of the env: depth noise and pixel dropout change the depth image, are deterministic for a
seed and leave the scene alone; gap position ranges hold; the defaults draw exactly the scenes they always drew."""

import numpy as np
import pytest

from common.sim.camera import DROPOUT_DEPTH, corrupt_depth
from common.sim.env import SqueezeDroneEnv, body_width_m
from common.sim.scene import SceneParams, generate_scene

SHAPE = (32, 56)  # small renders: the faults are per pixel, the size does not matter


def _depth_env(**kw) -> SqueezeDroneEnv:
    return SqueezeDroneEnv(depth_shape=SHAPE, **kw)


def test_corrupt_depth_noise_and_dropout_statistics():
    img = np.full((1, 200, 200), 0.5, np.float32)
    noisy = corrupt_depth(img.copy(), np.random.default_rng(1), noise_m=0.05, dropout=0.0, max_range=10.0)
    assert noisy.std() == pytest.approx(0.005, rel=0.05)  # 0.05 m over a 10 m range
    assert abs(float(noisy.mean()) - 0.5) < 1e-3
    dropped = corrupt_depth(img.copy(), np.random.default_rng(1), noise_m=0.0, dropout=0.01, max_range=10.0)
    frac = float((dropped == DROPOUT_DEPTH).mean())
    assert 0.008 < frac < 0.012 and np.all((dropped == 0.5) | (dropped == DROPOUT_DEPTH))
    again = corrupt_depth(img.copy(), np.random.default_rng(1), noise_m=0.05, dropout=0.0, max_range=10.0)
    assert np.array_equal(noisy, again)
    edge = corrupt_depth(np.ones((1, 50, 50), np.float32), np.random.default_rng(2), 0.5, 0.0, 10.0)
    assert edge.max() <= 1.0 and edge.min() >= 0.0  # clipped back to [0, 1]


def test_default_env_is_unchanged():
    """No faults by default: the observation is the clean render, and the default scene is the one the
    generator always drew (the gap's y is the third uniform draw over [-0.8, 0.8])."""
    env = _depth_env()
    try:
        obs, _ = env.reset(seed=11)
        assert env._depth_rng is None
        assert np.array_equal(obs["depth"], env.render_depth())
        obs, *_ = env.step(np.zeros(5, np.float32))
        assert np.array_equal(obs["depth"], env.render_depth())
    finally:
        env.close()
    rng = np.random.default_rng(5)
    scene = generate_scene(np.random.default_rng(5), SceneParams())
    rng.uniform(0.5, 0.5), rng.uniform(0.5, 0.5)
    assert scene.gap_center[1] == float(rng.uniform(-0.8, 0.8))


def test_noise_and_dropout_change_depth_and_are_deterministic_for_a_seed():
    clean, noisy, dropped = _depth_env(), _depth_env(depth_noise=0.05), _depth_env(pixel_dropout=0.05)
    try:
        c0, _ = clean.reset(seed=3)
        n0, _ = noisy.reset(seed=3)
        d0, _ = dropped.reset(seed=3)
        assert noisy.scene == clean.scene == dropped.scene  # the faults are drawn after the scene
        diff = n0["depth"] - c0["depth"]
        inside = (c0["depth"] > 0.05) & (c0["depth"] < 0.95)  # away from the clip
        assert diff[inside].std() == pytest.approx(0.005, rel=0.25)
        extra_far = float((d0["depth"] == DROPOUT_DEPTH).mean() - (c0["depth"] == DROPOUT_DEPTH).mean())
        assert extra_far > 0.02 and np.array_equal(d0["depth"] != c0["depth"], (d0["depth"] == DROPOUT_DEPTH)
                                                   & (c0["depth"] != DROPOUT_DEPTH))
        act = np.array([0.3, 0.0, 0.0, 0.0, 0.0], np.float32)
        n1, *_ = noisy.step(act)
        assert not np.array_equal(n1["depth"] - n0["depth"], np.zeros_like(n0["depth"]))
        # the same seed: the same faults, on a fresh env as on this one
        other = _depth_env(depth_noise=0.05)
        try:
            m0, _ = other.reset(seed=3)
            m1, *_ = other.step(act)
            assert np.array_equal(m0["depth"], n0["depth"]) and np.array_equal(m1["depth"], n1["depth"])
        finally:
            other.close()
        r0, _ = noisy.reset(seed=3)
        assert np.array_equal(r0["depth"], n0["depth"])
        s0, _ = noisy.reset(seed=4)
        s_clean, _ = clean.reset(seed=4)
        assert not np.array_equal(s0["depth"] - s_clean["depth"], diff)  # another seed, other noise
    finally:
        for e in (clean, noisy, dropped):
            e.close()


def test_faults_refused_without_a_camera_and_out_of_range():
    with pytest.raises(ValueError, match="depth observation"):
        SqueezeDroneEnv(obs_mode="state", depth_noise=0.02)
    with pytest.raises(ValueError, match="pixel_dropout"):
        SqueezeDroneEnv(obs_mode="state", pixel_dropout=1.0)
    with pytest.raises(ValueError, match="depth_noise"):
        SqueezeDroneEnv(obs_mode="state", depth_noise=-0.1)


def test_gap_position_ranges():
    default, beyond = SqueezeDroneEnv(obs_mode="state"), SqueezeDroneEnv(obs_mode="state", gap_lateral=(0.8, 1.0))
    high = SqueezeDroneEnv(obs_mode="state", gap_z=(1.7, 1.9), gap_width=(0.45, 0.55))
    ys, zs = [], []
    for s in range(40):
        default.reset(seed=s)
        beyond.reset(seed=s)
        high.reset(seed=s)
        ys.append(beyond.scene.gap_center[1])
        zs.append(high.scene.gap_center[2])
        assert 0.45 <= high.scene.gap_size[0] <= 0.55
        # one draw for the gap's y either way: the start pose and the person are the default scene's
        assert (beyond.scene.start_pos, beyond.scene.person_pos) == (default.scene.start_pos, default.scene.person_pos)
    ys = np.array(ys)
    assert np.all((np.abs(ys) >= 0.8) & (np.abs(ys) <= 1.0)) and (ys > 0).any() and (ys < 0).any()
    assert all(1.7 <= z <= 1.9 for z in zs)
    for bad in (1.4, (1.0, 0.8), (-0.1, 0.5)):
        with pytest.raises(ValueError, match="gap_lateral"):
            SqueezeDroneEnv(obs_mode="state", gap_lateral=bad)
    with pytest.raises(ValueError, match="gap_z"):
        SqueezeDroneEnv(obs_mode="state", gap_z=(0.1, 1.0))


def test_body_widths_from_the_drone_geometry():
    env = SqueezeDroneEnv(obs_mode="state", morphology="fixed")
    env.reset(seed=0)
    assert body_width_m("fixed") == pytest.approx(env.width_m(), abs=1e-6)  # the geoms agree
    assert body_width_m("fixed") == pytest.approx(0.470, abs=1e-3)
    assert body_width_m("fixed-h") == body_width_m("squeezable") == pytest.approx(0.524 * body_width_m("fixed"))
    with pytest.raises(ValueError, match="morphology"):
        body_width_m("rigid")
