"""The typed run config: TOML + overrides, type checks, round trip."""

import pytest

from common.config import ConfigError, load_config, to_toml


def test_defaults_are_the_paper_table_1():
    c = load_config(None)
    lc = c.learner
    assert (lc.actor_lr, lc.critic_lr, lc.tau, lc.gamma, lc.critic_weight_decay, lc.batch_size) == (
        2.5e-4, 2.5e-3, 0.01, 0.95, 1e-4, 64)
    assert c.replay.capacity == 500_000 and lc.hidden == (400, 300)
    assert c.listen == "tcp/127.0.0.1:7447"


def test_toml_then_overrides_and_round_trip(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('run = "a"\nactors = 2\n[learner]\ndevice = "cpu"\nhidden = [64, 32]\n[env]\ndepth_shape = "64x112"\n')
    c = load_config(f, {"actors": 3, "learner.publish_every": 5, "seed": None})
    assert c.run == "a" and c.actors == 3 and c.learner.publish_every == 5 and c.learner.hidden == (64, 32)
    assert c.env.depth_shape == (64, 112)
    g = tmp_path / "g.toml"
    g.write_text(to_toml(c))
    assert load_config(g) == c


@pytest.mark.parametrize("text, match", [
    ("actorz = 2\n", "actorz = 2: unknown config key; known: "),
    ("[learner]\nbatch_size = 1.5\n", "learner.batch_size"),
    ("[env]\nmorphology = \"wobbly\"\n", "morphology"),
    ("[learner]\ndevice = \"tpu\"\n", "device"),
    ("run = \"a b\"\n", "run = 'a b' must be"),
    ("[learner]\npublish_every = 0\n", r"learner.publish_every = 0 is out of range; allowed: \[1, inf\]"),
    ("[replay]\nerror_buffer = 10.0\n", "replay.error_buffer = 10.0 is too small: the limiter needs >= "),
    ("[learner]\nbatches_per_query = 64\nbatch_size = 128\n", "exceeds replay.max_sample_batch = 4096"),
    ("[replay]\nmax_sample_batch = 5000\n", "replay.max_sample_batch = 5000 is out of range"),
    ("[actor]\npublish_interval_s = 0.0\n", "actor.publish_interval_s"),
    ("[env]\ndepth_shape = [60, 112]\n", "multiples of 16"),
    ("[replay\n", "cannot read config"),
])
def test_bad_configs_say_what_is_wrong(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(f)


def test_the_algorithm_settings_are_declared_once():
    """[learner] and [teacher] extend DDPGConfig: same keys, own defaults; the core gets exactly DDPGConfig."""
    from dataclasses import fields

    from common.config import DDPGConfig, LearnerConfig, TeacherConfig

    algo_keys = {f.name for f in fields(DDPGConfig)}
    for section in (LearnerConfig, TeacherConfig):
        assert algo_keys <= {f.name for f in fields(section)}, section
    cfg = load_config(None, {"learner.gamma": 0.9, "learner.publish_every": 7, "teacher.tau": 0.02})
    core = cfg.learner.algorithm()
    assert type(core) is DDPGConfig and core.gamma == 0.9 and core.algo == "ddpg"  # Table 1 otherwise
    assert cfg.teacher.algorithm().tau == 0.02 and cfg.teacher.algorithm().algo == "td3"
    for key, bad in (("learner.gamma", 2.0), ("teacher.algo", "sac"), ("learner.hidden", [0, 3])):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_config(None, {key: bad})


def test_an_unknown_key_is_named_with_its_section():
    with pytest.raises(ConfigError, match=r"learner\.gama = 0\.9: unknown config key; known: \[.*'gamma'"):
        load_config(None, {"learner.gama": 0.9})


def test_a_wrong_type_names_the_dotted_field_and_the_value():
    with pytest.raises(ConfigError, match=r"^actor\.n_step = 'three': Input should be a valid integer"):
        load_config(None, {"actor.n_step": "three"})
    with pytest.raises(ConfigError, match=r"^env = 5: Input should be a dictionary"):
        load_config(None, {"env": 5})


def test_every_bad_field_is_reported_one_per_line():
    with pytest.raises(ConfigError) as info:
        load_config(None, {"env.proprio": "maybe", "learner.batch_size": 1.5, "teacher.gamma": 2.0, "bogus": 1})
    lines = sorted(str(info.value).splitlines())  # in the order pydantic meets them
    assert len(lines) == 4, lines
    assert lines[0].startswith("bogus = 1: unknown config key")
    assert lines[1].startswith("env.proprio = 'maybe': Input should be a valid boolean")
    assert lines[2].startswith("learner.batch_size = 1.5: Input should be a valid integer")
    assert lines[3] == "teacher.gamma: expected in [0, 1], got 2.0"  # the section's own check, named in full


def test_text_forms_from_the_command_line_are_accepted():
    c = load_config(None, {"env.depth_shape": "128x224", "env.gap_width": "0.4, 0.6", "learner.hidden": "64,32",
                           "env.proprio": "yes", "replay.log": "off", "actors": 3.0, "seed": "7"})
    assert (c.env.depth_shape, c.env.gap_width, c.learner.hidden) == ((128, 224), (0.4, 0.6), (64, 32))
    assert c.env.proprio is True and c.replay.log is False
    assert c.actors == 3 and type(c.actors) is int and c.seed == 7
    with pytest.raises(ConfigError, match=r"env\.depth_shape = \['64', '112', '3'\]: Tuple should have at most 2"):
        load_config(None, {"env.depth_shape": "64x112x3"})


@pytest.mark.parametrize("key, bad, match", [
    ("actors", 3.5, r"actors = 3\.5: Input should be a valid integer, got a number with a fractional part"),
    ("learner.gamma", float("nan"), r"learner\.gamma = nan: Input should be a finite number"),
    ("replay.samples_per_insert", "inf", r"replay\.samples_per_insert = 'inf': Input should be a finite number"),
    ("env.gap_width", [0.5, float("inf")], r"env\.gap_width\[1\] = inf: Input should be a finite number"),
])
def test_fractional_ints_and_non_finite_floats_are_refused(key, bad, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, {key: bad})
