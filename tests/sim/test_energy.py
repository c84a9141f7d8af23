"""Energy in the env (power, energy, time squeezed, the ramped energy term), the opt-in gap size in the
privileged state, wide gap ranges, and the energy fields of `mac eval --json`; real MuJoCo models."""

import json

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from typer.testing import CliRunner

import common.sim  # noqa: F401  (selects EGL before mujoco loads)
from common.agent.spec import ObsSpec
from common.config import EnvConfig
from common.sim.energy import hover_power
from common.sim.env import (
    GAP_FIELDS,
    PROPRIO_INDEX,
    STATE_BOUND,
    STATE_DIM,
    STATE_FIELDS,
    SqueezeDroneEnv,
    state_dim,
    state_fields,
)
from common.sim.scripted import ScriptedPilot

HOVER_X = np.array([0, 0, 0, 0, -1], dtype=np.float32)
HOVER_H = np.array([0, 0, 0, 0, 1], dtype=np.float32)
HAND_P_X, HAND_P_H = 163.81, 203.35  # tests/unit/test_energy.py works them out


def _hover(env, action, steps):
    for _ in range(steps):
        _, r, term, trunc, info = env.step(action)
        assert not term
    return info


@pytest.mark.parametrize("morphology, hand", [("fixed", HAND_P_X), ("fixed-h", HAND_P_H)], ids=["X", "H"])
def test_hovering_draws_the_hand_computed_power(morphology, hand):
    env = SqueezeDroneEnv(morphology=morphology, obs_mode="state")
    env.reset(seed=2)
    info = _hover(env, HOVER_X, 40)  # 2 s: the drone holds its altitude
    assert info["power_w"] == pytest.approx(hand, rel=0.005)
    assert info["hover_power_w"] == pytest.approx(HAND_P_X, abs=0.01)
    env.close()


def test_hovering_in_h_costs_more_than_in_x_by_the_interference_ratio():
    powers = {}
    for morphology in ("fixed", "fixed-h"):
        env = SqueezeDroneEnv(morphology=morphology, obs_mode="state")
        env.reset(seed=4)
        powers[morphology] = _hover(env, HOVER_X, 40)["power_w"]
        env.close()
    assert powers["fixed-h"] / powers["fixed"] == pytest.approx(HAND_P_H / HAND_P_X, rel=0.005)


def test_the_squeezable_drone_pays_the_power_of_the_squeeze_it_reached():
    env = SqueezeDroneEnv(obs_mode="state")
    env.reset(seed=2)
    x = _hover(env, HOVER_X, 40)["power_w"]
    info = _hover(env, HOVER_H, 40)  # the servo holds xi a little short of xi_max (~0.98)
    assert info["xi"] > 0.95
    assert info["power_w"] == pytest.approx(hover_power(env.drone, env.xi), rel=0.005)
    assert HAND_P_X * 1.15 < info["power_w"] < HAND_P_H and x == pytest.approx(HAND_P_X, rel=0.005)
    env.close()


def test_episode_energy_is_the_integral_of_the_logged_power_and_squeezed_time_adds_up():
    env = SqueezeDroneEnv(obs_mode="state")
    _, info = env.reset(seed=1)
    assert info["energy_j"] == 0.0 and info["time_squeezed_s"] == 0.0
    pilot = ScriptedPilot(env)
    integral, squeezed_steps, steps = 0.0, 0, 0
    for _ in range(1000):
        _, _, term, trunc, info = env.step(pilot.act())
        integral += info["power_w"] * info["step_s"]
        squeezed_steps += info["xi"] > 0.5
        steps += 1
        assert info["energy_j"] == pytest.approx(integral, rel=1e-9)
        if term:
            break
    assert info["is_success"] and info["step_s"] == pytest.approx(env.unwrapped.n_substeps * env.timestep)
    # the pilot squeezed for the wall: time squeezed (per physics step) is about that many env steps
    assert info["time_squeezed_s"] > 0.5
    assert info["time_squeezed_s"] == pytest.approx(squeezed_steps * info["step_s"], abs=2 * info["step_s"])
    # a flight of `steps` steps costs roughly hover power: 0.8 to 1.5 times X hover for the time flown
    flown = steps * info["step_s"]
    assert 0.8 * HAND_P_X * flown < info["energy_j"] < 1.5 * HAND_P_X * flown
    _, info = env.reset(seed=2)
    assert info["energy_j"] == 0.0 and info["time_squeezed_s"] == 0.0
    env.close()


def test_energy_term_ramps_over_the_envs_own_steps_and_terms_sum():
    env = SqueezeDroneEnv(morphology="fixed-h", obs_mode="state", energy_weight=2.0, energy_ramp_steps=4)
    env.reset(seed=0)
    got = []
    for k in range(1, 7):
        if k == 3:
            env.reset(seed=1)  # the ramp counts steps since creation, across episodes
        _, r, _, _, info = env.step(HOVER_X)
        excess = (info["power_w"] - info["hover_power_w"]) / info["hover_power_w"]
        assert info["reward_energy"] == pytest.approx(-2.0 * min(1.0, k / 4) * excess, rel=1e-12)
        assert r == pytest.approx(sum(v for key, v in info.items() if key.startswith("reward_")), abs=1e-9)
        got.append(info["reward_energy"])
    assert got[0] < 0 and got[3] == pytest.approx(got[4], rel=0.1)  # fixed-h: ~0.24 excess, weight 2 once ramped
    assert env.energy_weight_now == 2.0
    off = SqueezeDroneEnv(morphology="fixed-h", obs_mode="state")
    off.reset(seed=0)
    assert off.step(HOVER_X)[4]["reward_energy"] == 0.0
    env.close()
    off.close()


def test_an_actor_core_of_a_resumed_run_goes_on_along_the_ramp_from_the_runs_steps():
    import gymnasium as gym

    from common.agent.actor import ActorCore, NetPolicy
    from common.agent.spec import state_obs
    from common.sim.registration import ENV_ID

    envs = [gym.make(ENV_ID, morphology="fixed-h", obs_mode="state", energy_weight=2.0, energy_ramp_steps=100)
            for _ in range(2)]
    core = ActorCore(envs, state_obs, NetPolicy(ObsSpec(obs_mode="state").dim, 5, (8,)), None,
                     np.random.default_rng(0))
    core.reset([0, 1])
    core.step()
    assert core.stats()["energy_weight"] == pytest.approx(2.0 * 1 / 100)
    assert core.catch_up_env_steps(40) == 2  # the run made 40 steps an env before this core began
    core.step()
    assert [e.unwrapped.total_steps for e in envs] == [42, 42]
    assert core.stats()["energy_weight"] == pytest.approx(2.0 * 42 / 100)
    assert core.catch_up_env_steps(0) == 0
    core.close()


def test_gap_size_in_the_privileged_state_is_opt_in_and_bounded():
    plain = SqueezeDroneEnv(obs_mode="state", gap_width=(0.28, 0.70), gap_height=(0.4, 0.6))
    obs, _ = plain.reset(seed=5)
    assert obs.shape == (STATE_DIM,) == plain.observation_space.shape and state_dim() == STATE_DIM
    env = SqueezeDroneEnv(obs_mode="state", gap_width=(0.28, 0.70), gap_height=(0.4, 0.6), state_gap=True)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (STATE_DIM + 2,) == (state_dim(True),)
    assert state_fields(True)[STATE_DIM:] == GAP_FIELDS and state_fields(True)[:STATE_DIM] == STATE_FIELDS
    obs, _ = env.reset(seed=5)
    assert obs[STATE_DIM:] == pytest.approx(env.scene.gap_size, abs=1e-6)
    assert np.array_equal(obs[:STATE_DIM], plain.privileged_state())  # same scene, same base state
    assert np.array_equal(obs[list(PROPRIO_INDEX)], plain.privileged_state()[list(PROPRIO_INDEX)])
    assert np.array_equal(plain.privileged_state(state_gap=True), obs)  # a gap-aware teacher's input, on request
    for _ in range(5):
        obs, *_ = env.step(HOVER_X)
        assert env.observation_space.contains(obs) and np.abs(obs).max() <= STATE_BOUND
        assert 0.28 <= obs[STATE_DIM] <= 0.70 and 0.4 <= obs[STATE_DIM + 1] <= 0.6
    # the policy input's size follows the flag, in state mode only
    assert ObsSpec.of(EnvConfig(obs_mode="state", state_gap=True)).dim == STATE_DIM + 2
    assert ObsSpec.of(EnvConfig(obs_mode="state")).dim == STATE_DIM
    assert ObsSpec.of(EnvConfig(state_gap=True)).dim == ObsSpec().dim
    made = EnvConfig(obs_mode="state", state_gap=True).make()
    assert made.observation_space.shape == (STATE_DIM + 2,)
    for e in (plain, env, made):
        e.close()


def test_a_wide_gap_range_opens_the_drawn_gap_and_the_x_drone_fits_its_wide_end():
    env = SqueezeDroneEnv(morphology="fixed", obs_mode="state", gap_width=(0.28, 0.70))
    widths = []
    for seed in range(40):
        env.reset(seed=seed)
        gw, _ = env.scene.gap_size
        widths.append(gw)
        # the side blocks' inner faces stand exactly the drawn width apart
        left, right = (env._scene_bodies.gap[i][0] for i in (0, 1))
        big = float(env.model.geom_size[env._scene_bodies.gap[0][1]][1])
        opening = (env.data.mocap_pos[left][1] - big) - (env.data.mocap_pos[right][1] + big)
        assert opening == pytest.approx(gw, abs=1e-9)
    assert 0.28 <= min(widths) < 0.35 and 0.63 < max(widths) <= 0.70
    wide = SqueezeDroneEnv(morphology="fixed", obs_mode="state", gap_width=0.70)
    pilot = ScriptedPilot(wide, squeeze=False)
    wide.reset(seed=1)
    for _ in range(1000):
        _, _, term, _, info = wide.step(pilot.act())
        if term:
            break
    assert info["gap_passed"] and info["is_success"] and info["time_squeezed_s"] == 0.0
    env.close()
    wide.close()


def test_mac_eval_json_has_the_energy_fields_and_is_deterministic_for_a_seed():
    from mac.cli import app

    args = ["eval", "--policy", "scripted", "-n", "2", "--seed", "7", "--max-steps", "400", "--json"]
    runs = []
    for _ in range(2):
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        runs.append(json.loads(result.output.strip().splitlines()[-1]))
    a, b = runs
    assert a == b
    assert a["success_rate"] == 1.0  # the scripted pilot flies both scenes
    assert a["energy_j_mean"] > 0 and a["energy_per_success_j"] == pytest.approx(a["energy_j_mean"])
    assert a["time_squeezed_s"] > 0.5
    assert 0.5 < a["mean_xi_at_wall"] <= 1.0
    # the pilot squeezes 1 m before the wall; xi passes 0.5 a little later (the servo takes 0.45 s)
    assert 0.2 < a["xi_onset_distance_m"] < 1.0
