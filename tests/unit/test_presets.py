"""Presets: the paper keeps Table 1 and the paper's rules; mac is the recipe; files and CLI override both."""

import pytest

from common.config import PRESETS, ConfigError, load_config


def test_paper_preset_is_table_1_and_the_papers_rules():
    c = load_config(preset="paper")
    assert (c.learner.actor_lr, c.learner.critic_lr, c.learner.tau, c.learner.gamma) == (2.5e-4, 2.5e-3, 0.01, 0.95)
    assert c.learner.algo == "ddpg" and c.actor.n_step == 1 and c.env.max_episode_steps == 1000
    assert (c.env.time_penalty, c.env.gap_bonus, c.env.start_curriculum, c.env.squeeze_cost) == (0, 0, 0, 0)
    assert (c.teacher.algo, c.teacher.gamma, c.teacher.hidden) == ("ddpg", 0.95, (400, 300))


def test_mac_preset_then_file_then_cli(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[env]\ntime_penalty = 0.3\n")
    c = load_config(f, {"env.gap_bonus": 7.0}, preset="mac")
    assert c.env.time_penalty == 0.3 and c.env.gap_bonus == 7.0  # file and CLI win over the preset
    assert c.env.start_curriculum == PRESETS["mac"]["env.start_curriculum"]  # the rest of the preset stays
    assert c.learner.algo == "td3" and c.actor.n_step == 3 and c.teacher.n_step == 3


def test_unknown_preset_and_bad_values_name_the_field():
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config(preset="nope")
    with pytest.raises(ConfigError, match="env.start_curriculum"):
        load_config(overrides={"env.start_curriculum": 1.5})
    with pytest.raises(ConfigError, match="learner.algo"):
        load_config(overrides={"learner.algo": "sac"})
    with pytest.raises(ConfigError, match="env.morphology"):
        load_config(overrides={"env.morphology": "floppy"})


def test_the_policy_input_size_follows_the_observation_settings():
    from common.config import load_config
    from common.sim.env import PROPRIO_FIELDS, STATE_DIM

    assert load_config(None).obs_dim == 65  # the paper: VAE latent 64 + xi
    assert load_config(None, {"env.proprio": True}).obs_dim == 65 + len(PROPRIO_FIELDS)
    state = load_config(None, preset="mac-state")
    assert state.obs_dim == STATE_DIM and state.env.env_kwargs()["obs_mode"] == "state"
    assert "proprio" not in state.env.env_kwargs()
