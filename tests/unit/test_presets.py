"""Presets: the paper keeps Table 1 and the paper's rules; mac is the recipe; files and CLI override both."""

import pytest

from common.config import PRESETS, ConfigError, load_config


def test_paper_preset_is_table_1_and_the_papers_rules():
    c = load_config(preset="paper")
    ag = c.agent
    assert (ag.actor_lr, ag.critic_lr, ag.tau, ag.gamma) == (2.5e-4, 2.5e-3, 0.01, 0.95)
    assert ag.algo == "ddpg" and ag.n_step == 1 and ag.hidden == (400, 300) and c.env.max_episode_steps == 1000
    assert ag.samples_per_insert / ag.batch_size == 0.5  # one update of 64 every two env steps, as the paper
    assert (c.env.time_penalty, c.env.gap_bonus, c.env.start_curriculum, c.env.squeeze_cost) == (0, 0, 0, 0)


def test_mac_preset_then_file_then_cli(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[env]\ntime_penalty = 0.3\n")
    c = load_config(f, {"env.gap_bonus": 7.0}, preset="mac")
    assert c.env.time_penalty == 0.3 and c.env.gap_bonus == 7.0  # file and CLI win over the preset
    assert c.env.start_curriculum == PRESETS["mac"]["env.start_curriculum"]  # the rest of the preset stays
    ag = c.agent
    assert ag.algo == "td3" and ag.n_step == 3 and ag.hidden == (256, 256) and ag.critic_layer_norm
    assert ag.samples_per_insert / ag.batch_size == 1.0 and ag.warmup_steps == ag.min_size_to_sample == 5000
    state = load_config(preset="mac-state")
    assert state.agent == load_config(preset="mac").agent  # one recipe, whichever the observation


def test_unknown_preset_and_bad_values_name_the_field():
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config(preset="nope")
    with pytest.raises(ConfigError, match="env.start_curriculum"):
        load_config(overrides={"env.start_curriculum": 1.5})
    with pytest.raises(ConfigError, match="agent.algo"):
        load_config(overrides={"agent.algo": "sac"})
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


def test_the_pixels_recipe_lowers_its_actors_and_a_file_can_take_that_back(tmp_path):
    assert load_config(preset="pixels").actor.nice == 5
    assert load_config(None).actor.nice == 5  # every run's actors yield to the learner that paces it
    f = tmp_path / "c.toml"
    f.write_text("[actor]\nnice = 0\n")
    assert load_config(f, preset="pixels").actor.nice == 0
