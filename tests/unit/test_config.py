"""The typed run config: TOML + overrides, type checks, round trip."""

import pytest

from common.config import ConfigError, load_config, to_toml


def test_defaults_are_the_paper_table_1():
    c = load_config(None)
    ag = c.agent
    assert (ag.actor_lr, ag.critic_lr, ag.tau, ag.gamma, ag.critic_weight_decay, ag.batch_size) == (
        2.5e-4, 2.5e-3, 0.01, 0.95, 1e-4, 64)
    assert ag.capacity == 500_000 and ag.hidden == (400, 300) and ag.algo == "ddpg" and ag.n_step == 1
    assert c.listen == "tcp/127.0.0.1:7447"


def test_toml_then_overrides_and_round_trip(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('run = "a"\nactors = 2\n[learner]\ndevice = "cpu"\n[agent]\nhidden = [64, 32]\n'
                 '[env]\ndepth_shape = "64x112"\n')
    c = load_config(f, {"actors": 3, "learner.publish_every": 5, "seed": None})
    assert c.run == "a" and c.actors == 3 and c.learner.publish_every == 5 and c.agent.hidden == (64, 32)
    assert c.env.depth_shape == (64, 112)
    g = tmp_path / "g.toml"
    g.write_text(to_toml(c))
    assert load_config(g) == c


@pytest.mark.parametrize("text, match", [
    ("actorz = 2\n", "actorz = 2: unknown config key; known: "),
    ("[agent]\nbatch_size = 1.5\n", "agent.batch_size"),
    ("[env]\nmorphology = \"wobbly\"\n", "morphology"),
    ("[learner]\ndevice = \"tpu\"\n", "device"),
    ("run = \"a b\"\n", "run = 'a b' must be"),
    ("[learner]\npublish_every = 0\n", r"learner.publish_every = 0 is out of range; allowed: \[1, inf\]"),
    ("[agent]\nerror_buffer = 10.0\n", "agent.error_buffer = 10.0 is too small: the limiter needs >= "),
    ("[learner]\nbatches_per_query = 64\n[agent]\nbatch_size = 128\n", "exceeds replay.max_sample_batch = 4096"),
    ("[teacher]\nbatch_size = 64\n", r"teacher.batch_size = 64: unknown config key"),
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


def test_one_agent_config_for_both_runners():
    """The algorithm is declared once ([agent]); no other section carries an algorithm key."""
    from dataclasses import fields

    from common.config import AgentConfig, RunConfig

    algo_keys = {f.name for f in fields(AgentConfig)}
    config = RunConfig()
    for f in fields(RunConfig):
        section = getattr(config, f.name)
        if f.name != "agent" and hasattr(section, "__dataclass_fields__"):
            assert not algo_keys & {g.name for g in fields(section)}, f"[{f.name}] repeats agent keys"
    cfg = load_config(None, {"agent.gamma": 0.9, "learner.publish_every": 7, "agent.tau": 0.02})
    assert type(cfg.agent) is AgentConfig and cfg.agent.gamma == 0.9 and cfg.agent.tau == 0.02
    assert cfg.agent.algo == "ddpg"  # Table 1 otherwise
    for key, bad in (("agent.gamma", 2.0), ("agent.algo", "sac"), ("agent.hidden", [0, 3]), ("agent.noise", "pink")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_config(None, {key: bad})


def test_an_unknown_key_is_named_with_its_section():
    with pytest.raises(ConfigError, match=r"agent\.gama = 0\.9: unknown config key; known: \[.*'gamma'"):
        load_config(None, {"agent.gama": 0.9})


def test_a_wrong_type_names_the_dotted_field_and_the_value():
    with pytest.raises(ConfigError, match=r"^agent\.n_step = 'three': Input should be a valid integer"):
        load_config(None, {"agent.n_step": "three"})
    with pytest.raises(ConfigError, match=r"^env = 5: Input should be a dictionary"):
        load_config(None, {"env": 5})


def test_every_bad_field_is_reported_one_per_line():
    with pytest.raises(ConfigError) as info:
        load_config(None, {"env.proprio": "maybe", "agent.batch_size": 1.5, "agent.gamma": 2.0, "bogus": 1})
    lines = sorted(str(info.value).splitlines())  # in the order pydantic meets them
    assert len(lines) == 3, lines  # the section's own check (gamma) runs once its types are right
    assert lines[0].startswith("agent.batch_size = 1.5: Input should be a valid integer")
    assert lines[1].startswith("bogus = 1: unknown config key")
    assert lines[2].startswith("env.proprio = 'maybe': Input should be a valid boolean")
    with pytest.raises(ConfigError, match=r"^agent\.gamma: expected in \[0, 1\], got 2\.0$"):
        load_config(None, {"agent.gamma": 2.0})  # the section's own check, named in full


def test_text_forms_from_the_command_line_are_accepted():
    c = load_config(None, {"env.depth_shape": "128x224", "env.gap_width": "0.4, 0.6", "agent.hidden": "64,32",
                           "env.proprio": "yes", "replay.log": "off", "actors": 3.0, "seed": "7"})
    assert (c.env.depth_shape, c.env.gap_width, c.agent.hidden) == ((128, 224), (0.4, 0.6), (64, 32))
    assert c.env.proprio is True and c.replay.log is False
    assert c.actors == 3 and type(c.actors) is int and c.seed == 7
    with pytest.raises(ConfigError, match=r"env\.depth_shape = \['64', '112', '3'\]: Tuple should have at most 2"):
        load_config(None, {"env.depth_shape": "64x112x3"})


@pytest.mark.parametrize("key, bad, match", [
    ("actors", 3.5, r"actors = 3\.5: Input should be a valid integer, got a number with a fractional part"),
    ("agent.gamma", float("nan"), r"agent\.gamma = nan: Input should be a finite number"),
    ("agent.samples_per_insert", "inf", r"agent\.samples_per_insert = 'inf': Input should be a finite number"),
    ("env.gap_width", [0.5, float("inf")], r"env\.gap_width\[1\] = inf: Input should be a finite number"),
])
def test_fractional_ints_and_non_finite_floats_are_refused(key, bad, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, {key: bad})


def test_a_config_file_that_is_not_utf8_is_a_config_error_naming_the_file(tmp_path):
    f = tmp_path / "binary.toml"
    f.write_bytes(b"\x8c\x93\xff run = 1\n")
    with pytest.raises(ConfigError, match=r"cannot read config .*binary\.toml: not UTF-8 text"):
        load_config(f)


@pytest.mark.parametrize("name", ["r\u00e9sum\u00e9", "\u0661\u0662", "run\u00b2", "a.b", "../x", "", "x" * 65])
def test_run_names_are_ascii_letters_digits_dash_and_underscore(name):
    assert name == "" or not name.isascii() or not name.replace("-", "").replace("_", "").isalnum() or len(name) > 64
    with pytest.raises(ConfigError, match=r"run = .* must be 1-64 ASCII letters, digits, - or _"):
        load_config(None, {"run": name} if name else {"run": ""})


def test_good_run_names_pass_and_are_zenoh_keys():
    from common.wire import protocol

    for name in ("a", "Run-1_x", "x" * 64):
        assert load_config(None, {"run": name}).run == name
        protocol.Keys(name)


@pytest.mark.parametrize("size", [1, 100, 1023, 1024, (1 << 20), (64 << 20)])
def test_a_max_message_size_below_the_largest_weights_message_is_refused(size):
    with pytest.raises(ConfigError, match=rf"bus\.max_message_size = {size} .*at least \d+ bytes"):
        load_config(None, {"bus.max_message_size": size})


def test_max_message_size_zero_is_zenohs_default_and_the_minimum_fits_every_weights_message():
    from common.config import MIN_MESSAGE_SIZE
    from common.wire import protocol

    assert load_config(None, {"bus.max_message_size": 0}).bus.max_message_size == 0
    assert MIN_MESSAGE_SIZE > 4 * protocol.MAX_WEIGHT_ELEMENTS  # float32 payload plus headers
    assert load_config(None, {"bus.max_message_size": MIN_MESSAGE_SIZE}).bus.max_message_size == MIN_MESSAGE_SIZE
    assert load_config(None).bus.max_message_size >= MIN_MESSAGE_SIZE  # the default passes its own rule
