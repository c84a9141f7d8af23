"""The one typed configuration of a run: frozen dataclasses, loaded from TOML plus CLI overrides.

Every service receives the whole `RunConfig` file but unpacks only its own section into explicit
keyword arguments at its edge; core classes never see this object.
"""

from __future__ import annotations

import dataclasses
import functools
import tomllib
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Annotated, Any, get_type_hints

from pydantic import BeforeValidator, ConfigDict, TypeAdapter, ValidationError
from pydantic_core import ErrorDetails

from common.sim.registration import DEFAULT_DEPTH_SHAPE, MORPHOLOGIES, OBS_MODES

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
RUN_DIR = "runs"  # the folder that holds runs, when none is given


def _split_text(value):
    """A pair written as text, "400x300" or "64,112" (CLI options, hand-written files): its parts."""
    if isinstance(value, str):
        return [v for v in value.replace("x", ",").split(",") if v.strip()]
    return value


IntPair = Annotated[tuple[int, int], BeforeValidator(_split_text)]
FloatPair = Annotated[tuple[float, float], BeforeValidator(_split_text)]


ADAM_IMPLS = ("fused", "foreach", "for-loop")
ALGOS = ("ddpg", "td3")
NOISE_KINDS = ("gaussian", "ou")


@dataclass(frozen=True)
class AgentConfig:
    """The one agent, whichever runner runs it (`[agent]`): algorithm, nets, learning rates, gamma, tau,
    n-step returns, exploration noise, warm-up, the replay ratio and the buffer. The local runner
    (`mac teacher`) and the distributed one (`mac up`) read exactly this. Defaults: the paper's Table 1."""

    algo: str = "ddpg"  # "ddpg" | "td3"
    actor_lr: float = 2.5e-4
    critic_lr: float = 2.5e-3
    tau: float = 0.01  # Polyak: target <- (1 - tau) * target + tau * online (paper: 0.99 kept)
    gamma: float = 0.95
    critic_weight_decay: float = 1e-4  # L2 on the critic, through Adam's weight_decay
    batch_size: int = 64  # transitions per update
    hidden: IntPair = (400, 300)
    # "fused" | "foreach" | "for-loop". On CPU, 1 thread, 400-300 nets: fused ~300 updates/s,
    # foreach ~250, for-loop ~240 (CPU foreach kernels loop per tensor; fused is one kernel).
    adam_impl: str = "fused"
    policy_noise: float = 0.2  # TD3 target smoothing noise (action units)
    noise_clip: float = 0.5
    policy_delay: int = 2  # TD3: critic updates per actor / target update
    critic_layer_norm: bool = False
    n_step: int = 1  # n-step returns, assembled where the episode is known (the actor core)
    noise: str = "gaussian"  # exploration: "gaussian" or "ou"
    noise_sigma: float = 0.2  # in action units ([-1, 1])
    ou_theta: float = 0.15
    warmup_steps: int = 0  # env steps of uniform random actions before the policy acts (each actor core)
    # The replay ratio, in the replay service's unit in both runners: sampled transitions per inserted one
    # (32 with batch 64: one update every two env steps). Kept within error_buffer by the rate limiter.
    samples_per_insert: float = 32.0
    min_size_to_sample: int = 1_000  # no update before the buffer holds this many transitions
    error_buffer: float = 64_000.0  # slack of the ratio, in sampled transitions
    capacity: int = 500_000  # Table 1
    # Asymmetric actor-critic (Pinto et al. 2018): in depth mode the critics take the env's privileged state
    # (carried beside every transition) and the action, the actor its vision input. Training-time only: the
    # policy file holds the vision actor alone.
    asymmetric: bool = False
    # Demonstrations (Wu et al. 2026 seed RL with planner flights): each actor core's first demo_episodes episodes
    # per env are flown by the scripted privileged pilot (common.sim.scripted; it squeezes only a squeezable body)
    # instead of the policy, and their rows go to the replay like the policy's (policy_version -1). 0: none.
    demo_episodes: int = 0
    demo_noise: bool = False  # the exploration noise (noise, noise_sigma) on top of the pilot's actions

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo: expected one of {ALGOS}, got {self.algo!r}")
        if self.policy_delay < 1:
            raise ValueError(f"policy_delay: expected >= 1, got {self.policy_delay}")
        if self.policy_noise < 0 or self.noise_clip < 0:
            raise ValueError(f"policy_noise and noise_clip: expected >= 0, got {self.policy_noise}, {self.noise_clip}")
        for name in ("actor_lr", "critic_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau: expected in (0, 1], got {self.tau}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"gamma: expected in [0, 1], got {self.gamma}")
        if self.critic_weight_decay < 0:
            raise ValueError(f"critic_weight_decay: expected >= 0, got {self.critic_weight_decay}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {self.batch_size}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden: expected positive layer sizes, got {self.hidden}")
        if self.adam_impl not in ADAM_IMPLS:
            raise ValueError(f"adam_impl: expected one of {ADAM_IMPLS}, got {self.adam_impl!r}")
        if self.noise not in NOISE_KINDS:
            raise ValueError(f"noise: expected one of {NOISE_KINDS}, got {self.noise!r}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps: expected >= 0, got {self.warmup_steps}")
        if self.demo_episodes < 0:
            raise ValueError(f"demo_episodes: expected >= 0 (episodes per env the scripted pilot flies; 0: none), "
                             f"got {self.demo_episodes}")


@dataclass(frozen=True)
class EnvConfig:
    """The env and its task rules (reward terms, start curriculum); see `SqueezeDroneEnv`."""

    morphology: str = "squeezable"  # "squeezable", "fixed" (welded at X) or "fixed-h" (welded at H)
    depth_shape: IntPair = DEFAULT_DEPTH_SHAPE
    gap_width: FloatPair = (0.5, 0.5)  # (min, max) metres
    max_episode_steps: int = 1000
    progress_weight: float = 10.0
    success_bonus: float = 100.0
    collision_penalty: float = 50.0
    gap_bonus: float = 0.0
    time_penalty: float = 0.0
    squeeze_cost: float = 0.0
    heading_penalty: float = 0.0
    energy_weight: float = 0.0  # reward per env step per unit of rotor power above X hover, relative to it
    energy_ramp_steps: int = 0  # the energy weight ramps from 0 over this many env steps of each env (0: none)
    lateral_weight: float = 1.0  # > 1: funnel-shaped approach to the gap (see SqueezeDroneEnv)
    start_curriculum: float = 0.0  # fraction of training episodes that start before or past the wall
    obs_mode: str = "depth"  # what actors observe: "depth" (VAE latent + xi, the paper) or "state" (privileged)
    proprio: bool = False  # depth mode: add velocity, attitude and the previous action to the policy input
    state_gap: bool = False  # append the gap's width and height to the privileged state (a state policy's input;
    # in depth mode with `[agent] asymmetric`, the critics')

    def env_kwargs(self, obs_mode: str | None = None) -> dict:
        """Keyword arguments of `gymnasium.make(ENV_ID, ...)` for this section."""
        obs_mode = obs_mode or self.obs_mode
        extra = {"proprio": True} if self.proprio and obs_mode == "depth" else {}
        if self.state_gap:
            extra["state_gap"] = True
        return dict(
            **extra, morphology=self.morphology, obs_mode=obs_mode, depth_shape=tuple(self.depth_shape),
            gap_width=tuple(self.gap_width), max_episode_steps=self.max_episode_steps,
            progress_weight=self.progress_weight, success_bonus=self.success_bonus,
            collision_penalty=self.collision_penalty, gap_bonus=self.gap_bonus, time_penalty=self.time_penalty,
            squeeze_cost=self.squeeze_cost, heading_penalty=self.heading_penalty, lateral_weight=self.lateral_weight,
            start_curriculum=self.start_curriculum, energy_weight=self.energy_weight,
            energy_ramp_steps=self.energy_ramp_steps,
        )

    def make(self, **overrides):
        """One env of this section: `gymnasium.make(ENV_ID, ...)`, keyword arguments overridden by `overrides`.
        A state-mode env renders nothing, so it takes no depth shape."""
        import gymnasium as gym

        from common.sim.registration import ENV_ID

        kwargs = {**self.env_kwargs(overrides.pop("obs_mode", None)), **overrides}
        if kwargs["obs_mode"] == "state":
            kwargs.pop("depth_shape")
        return gym.make(ENV_ID, **kwargs)


@dataclass(frozen=True)
class TeacherConfig:
    """The local runner on the privileged state (`mac teacher`): one process, no rendering, no bus. The agent
    it trains is `[agent]`; this section says only how long, over how many envs and how often to evaluate."""

    steps: int = 150_000  # env steps, all envs together
    n_envs: int = 8
    eval_every: int = 25_000
    torch_threads: int = 1


@dataclass(frozen=True)
class DistillConfig:
    """DAgger (`mac distill`, the experiment's student): the vision student fitted to a teacher's labels."""

    rounds: int = 5
    steps_per_round: int = 20_000  # env steps flown per round, all envs together
    n_envs: int = 8
    beta: float = 0.2  # share of episodes the teacher flies in rounds after the first (round 0: all)
    student_hidden: IntPair = (400, 300)  # the vision student's layers
    lr: float = 1e-3
    epochs: int = 8  # passes over the aggregate data set per round
    proprio: bool = True  # the student also sees velocity, roll/pitch and its previous action


# Scene seed blocks. Training scenes come from seed * 100_000 + env index (and the envs' own streams); the
# blocks below are never used for training. TUNING_SEEDS (900 000 on, and 800 000 on) have been looked at
# while choosing rules and settings; TEST_SEEDS are for final figures only.
TUNING_SEEDS = 900_000
TEST_SEEDS = 2_000_000
# The co-design study's block (`mac experiment --study codesign`, `mac sweep`, `mac robustness`): fresh scenes, flown
# at every gap width and robustness condition of the study; used for nothing else.
STUDY_SEEDS = 3_000_000
# The fresh block for the committed policies' one re-evaluation (issue 20, part 7: 200 episodes each), flown once,
# after every rule and setting was fixed.
FRESH_SEEDS = 4_000_000
STUDY_WIDTHS = (0.28, 0.32, 0.40, 0.50, 0.60, 0.70)  # the study's gap widths (m): just past H (0.246) to past X (0.47)


@dataclass(frozen=True)
class EvalConfig:
    """Held-out evaluation (`[eval]`): deterministic policy, normal start, scenes seed .. seed + episodes - 1."""

    seed: int = TUNING_SEEDS
    episodes: int = 30
    n_envs: int = 8  # envs flown side by side (results do not depend on it)
    max_episode_steps: int = 0  # time limit of a held-out episode; 0: [env]'s own


# The evaluator's block: seeds it flies after every evaluation period, part of the tuning block (best.pt is chosen
# on it, so it is looked at); final figures come from TEST_SEEDS.
EVALUATOR_SEEDS = 950_000


@dataclass(frozen=True)
class EvaluatorConfig:
    """The evaluator service of a run (`[evaluator]`, Acme's evaluator actor): every `every_s` seconds it takes the
    newest weights, flies `episodes` held-out scenes from `seed` (normal start, deterministic policy) and publishes
    the figures; the learner keeps the best evaluation's weights as learner/best.pt."""

    enabled: bool = True
    every_s: float = 120.0  # seconds between the ends of two evaluations
    episodes: int = 10
    seed: int = EVALUATOR_SEEDS  # scenes seed .. seed + episodes - 1; never a training seed (checked)
    max_episode_steps: int = 0  # 0: [eval]'s, else [env]'s
    nice: int = 10  # the process's niceness: evaluation yields the cores to training
    torch_threads: int = 1
    # at most this share of one core over time: after an evaluation that cost c CPU seconds the next one waits
    # at least c / max_cpu_share seconds (a block of 1 000-step timeouts costs a minute here)
    max_cpu_share: float = 0.15


@dataclass(frozen=True)
class ActorConfig:
    envs_per_actor: int = 1
    publish_batch: int = 64  # transitions per message
    publish_interval_s: float = 0.5  # flush a partial batch after this long
    torch_threads: int = 1
    resend_buffer: int = 20_000  # transitions kept until the replay says they are durable; full: stop stepping
    weights_period_s: float = 0.0  # take new weights at most this often (Acme's VariableClient period); 0: always
    # ask the learner for weights once a weights_period_s (a query) instead of receiving every broadcast: the bus
    # then carries one weights message per actor a period, whatever the learner's publish rate
    weights_pull: bool = False
    vae_path: str = ""  # empty: the shipped VAE for env.depth_shape
    # the actor's CPU priority, its threads' and its session group's (`common.runtime.priority`): each service
    # leads a session of its own, and the kernel's autogroups share the cores between them first. At 0 the actors
    # took the learner's core while the limiter then throttled them, and a core sat idle (0.15-0.22 of the machine
    # in the bench's 2x4 layout); at 5 none did, and the layout ran 7-17 % faster in turns (README). 0: leave it.
    nice: int = 5


@dataclass(frozen=True)
class ReplayConfig:
    max_sample_batch: int = 4096
    snapshot_interval_s: float = 300.0
    log: bool = True  # append-only log of accepted batches: a kill -9 loses nothing durable
    commit_interval_s: float = 1.0  # group commit (fsync) of the log; actors resend what is not durable
    # the log writes around the page cache (O_DIRECT) where its file system allows: a seventh of the CPU
    log_direct: bool = True
    # Hostile or runaway actors (docs: services/replay/server.py, "Admission"). An actor id not heard from for
    # actor_expiry_s (once its rows are durable) leaves the stream marks, the flow messages and the snapshot.
    actor_expiry_s: float = 3600.0
    max_actors: int = 1024  # actor ids tracked at once; rows from more are refused (rejected_quota)
    max_rows_per_s_per_actor: float = 20000.0  # token bucket, burst 2 s (an actor makes ~100-3000/s); 0: off
    # an actor may hold at most max(max_share_per_actor, 1 / active actors) of a full buffer (rejected_quota)
    max_share_per_actor: float = 0.5
    check_reward_bound: bool = True  # refuse rows beyond protocol.reward_bound / obs_bound (rejected_bounds)


@dataclass(frozen=True)
class LearnerConfig:
    """The learner service: how it is fed and heard (the algorithm is `[agent]`)."""

    device: str = "cpu"
    prefetch: int = 4  # sample queries in flight
    batches_per_query: int = 4  # batches of batch_size carried by one sample query
    publish_every: int = 20  # updates between weight broadcasts
    checkpoint_interval_s: float = 30.0  # written off the update thread: a kill -9 loses at most this much
    log_every: int = 100  # updates between TensorBoard points
    torch_threads: int = 1
    # `weights` queries answered per second per querier (burst: 2 s worth + 2 per configured actor); more are
    # refused with a short error (weights_queries_refused); actors get the weights on the next publish anyway
    weights_queries_per_s: float = 2.0
    weights_dtype: str = "float32"  # on the wire: "float16" halves every broadcast (actors compute in float32)


@dataclass(frozen=True)
class BusConfig:
    """How services reach each other. Default: plain TCP on loopback, nothing else listens."""

    secure: bool = False  # mutual TLS on every link (listen must be tls/...), the router checks access rules
    certs: str = ""  # the run's certificates (mac certs); empty: <run folder>/certs
    access_control: bool = True  # with secure: default deny, each identity only its own keys
    # bytes a link accepts in one message (Zenoh's own default: 1 GiB); the largest legitimate message is a
    # weights message of at most 64 MiB (protocol.MAX_WEIGHT_ELEMENTS). 0: Zenoh's default. See docs/secure-bus.md.
    max_message_size: int = 80 << 20


@dataclass(frozen=True)
class SupervisorConfig:
    restart_backoff_s: float = 1.0
    restart_backoff_max_s: float = 30.0
    stop_timeout_s: float = 60.0
    max_restarts: int = 5  # more restarts than this within restart_window_s: the service failed, stop the run
    restart_window_s: float = 120.0


@dataclass(frozen=True)
class RunConfig:
    # How load_config validates (pydantic): unknown keys and non-finite floats refused. The sections
    # (plain dataclasses without a config of their own) inherit it.
    __pydantic_config__ = ConfigDict(extra="forbid", allow_inf_nan=False)

    run: str = "default"
    run_dir: str = RUN_DIR
    seed: int = 0
    actors: int = 4
    max_steps: int = 0  # total env steps; 0 = until stopped
    listen: str = DEFAULT_ENDPOINT  # where `mac up`'s router listens; services connect here
    stats_interval_s: float = 1.0
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    evaluator: EvaluatorConfig = field(default_factory=EvaluatorConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    bus: BusConfig = field(default_factory=BusConfig)

    @property
    def path(self) -> Path:
        """This run's directory: checkpoints, snapshots, logs, TensorBoard, the saved config."""
        return Path(self.run_dir) / self.run

    @property
    def paths(self) -> RunPaths:
        return RunPaths(self.path)

    @property
    def cert_dir(self) -> Path:
        return Path(self.bus.certs) if self.bus.certs else self.path / "certs"

    @property
    def obs_dim(self) -> int:
        """The policy input's size (`common.agent.spec.ObsSpec`)."""
        from common.agent.spec import ObsSpec

        return ObsSpec.of(self.env).dim

    @property
    def state_dim(self) -> int:
        """The privileged state's width carried beside each transition: the env's state size (with the gap's
        size under `[env] state_gap`) with `[agent] asymmetric` in depth mode, else 0 (none)."""
        if not self.agent.asymmetric or self.env.obs_mode != "depth":
            return 0
        from common.agent.spec import ObsSpec

        return ObsSpec(obs_mode="state", state_gap=self.env.state_gap).dim


@dataclass(frozen=True)
class RunPaths:
    """The layout of a run folder, in one place."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.toml"

    @property
    def state(self) -> Path:
        return self.root / "state.json"

    @property
    def supervisor_log(self) -> Path:
        return self.root / "supervisor.log"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    def service_log(self, service: str, sid: str) -> Path:
        return self.logs / f"{service}-{sid}.log"

    @property
    def checkpoint(self) -> Path:
        return self.root / "learner" / "checkpoint.pt"

    @property
    def policy(self) -> Path:
        """The learner's actor as a policy file (`mac eval --policy`), written with each checkpoint."""
        return self.root / "learner" / "policy.pt"

    @property
    def best(self) -> Path:
        """The weights of the run's best held-out evaluation as a policy file (the learner keeps it)."""
        return self.root / "learner" / "best.pt"

    @property
    def evals(self) -> Path:
        """The evaluator's record: one JSON line per evaluation."""
        return self.root / "evaluator" / "evals.jsonl"

    @property
    def snapshot(self) -> Path:
        return self.root / "replay" / "replay.npz"

    def tb(self, service: str) -> Path:
        return self.root / "tb" / service


class ConfigError(ValueError):
    pass


# Named recipes: dotted-key overrides applied on top of the defaults, before a file and CLI options.
PRESETS: dict[str, dict[str, Any]] = {
    # The paper exactly: Table 1 (DDPG; `[agent]`'s defaults) and its episode rules (1 000 steps,
    # progress + success + collision only, every episode from the normal start).
    "paper": {
        "env.max_episode_steps": 1000, "env.progress_weight": 10.0, "env.success_bonus": 100.0,
        "env.collision_penalty": 50.0, "env.gap_bonus": 0.0, "env.time_penalty": 0.0, "env.squeeze_cost": 0.0,
        "env.heading_penalty": 0.0, "env.lateral_weight": 1.0, "env.start_curriculum": 0.0,
    },
    # The recipe MAC recommends (see the README's "Learning the task"): a time cost so that stalling
    # is not free, a one-off bonus for getting the whole drone through the gap, a funnel-shaped
    # approach (lining up pays 3x), a heading cost, a milder crash penalty, a start curriculum,
    # 400-step training episodes; TD3 (Fujimoto et al.'s settings, 256-256 nets) with 3-step returns,
    # gamma 0.99, a LayerNorm critic, 5 000 warm-up steps and one update of 128 per env step.
    "mac": {
        "env.max_episode_steps": 400, "env.time_penalty": 0.1, "env.gap_bonus": 50.0, "env.start_curriculum": 0.6,
        "env.collision_penalty": 10.0, "env.lateral_weight": 3.0, "env.heading_penalty": 0.2,
        "agent.algo": "td3", "agent.actor_lr": 3e-4, "agent.critic_lr": 3e-4, "agent.tau": 0.005,
        "agent.gamma": 0.99, "agent.critic_weight_decay": 0.0, "agent.batch_size": 128, "agent.hidden": [256, 256],
        "agent.critic_layer_norm": True, "agent.n_step": 3, "agent.warmup_steps": 5_000,
        "agent.min_size_to_sample": 5_000, "agent.samples_per_insert": 128.0,
        "teacher.steps": 80_000, "teacher.eval_every": 20_000,
    },
}
# The same recipe run by the distributed service on the privileged state (no camera).
PRESETS["mac-state"] = {**PRESETS["mac"], "env.obs_mode": "state", "actor.envs_per_actor": 4}
# The recipe from pixels (`make up`'s): the `mac` rules and TD3, an asymmetric actor-critic (the critics read the
# privileged state, the actor depth latents, xi and proprioception).
# The evaluator flies the training episodes' 400-step limit (a success takes about 100 steps; the final figures,
# `mac eval`, keep the paper's 1 000). Its actors run at nice 5, as every run's do by default (`actor.nice`).
PRESETS["pixels"] = {**PRESETS["mac"], "env.proprio": True, "agent.asymmetric": True,
                     "evaluator.max_episode_steps": 400}


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None,
                preset: str | None = None) -> RunConfig:
    """Defaults <- preset <- TOML file <- overrides (dotted keys such as "learner.device"), type-checked."""
    data: dict[str, Any] = {}
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
        _merge(data, PRESETS[preset])
    if path is not None:
        try:
            from_file = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except UnicodeDecodeError as exc:
            raise ConfigError(f"cannot read config {path}: not UTF-8 text (byte {exc.start}); "
                              "a config is a TOML file") from None
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read config {path}: {exc}") from exc
        for section, values in from_file.items():
            if isinstance(values, dict) and isinstance(data.get(section), dict):
                data[section].update(values)
            else:
                data[section] = values
    _merge(data, overrides or {})
    config = _build(data)
    _validate(config)
    return config


def _merge(data: dict[str, Any], dotted: dict[str, Any]) -> None:
    for key, value in dotted.items():
        if value is None:
            continue
        node = data
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value


@functools.cache
def _adapter() -> TypeAdapter[RunConfig]:
    """RunConfig's validator, built on first use (about 0.1 s: not at import)."""
    return TypeAdapter(RunConfig)


def _build(data: dict[str, Any]) -> RunConfig:
    """The typed config from nested dicts; every wrong key or value, one per line, named in full."""
    try:
        return _adapter().validate_python(data)
    except ValidationError as exc:
        raise ConfigError("\n".join(_describe(err) for err in exc.errors())) from None


def _describe(err: ErrorDetails) -> str:
    """One of pydantic's errors as a line: the field's dotted path, the value given, what is expected."""
    loc = err["loc"]
    path = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc).lstrip(".")
    if err["type"] == "value_error":  # a section's own checks (AgentConfig's): the message starts with the field
        return f"{path}.{err['ctx']['error']}"
    if err["type"] == "unexpected_keyword_argument":
        section = RunConfig
        for name in loc[:-1]:
            section = get_type_hints(section)[name]
        return f"{path} = {err['input']!r}: unknown config key; known: {sorted(f.name for f in fields(section))}"
    return f"{path} = {err['input']!r}: {err['msg']}"


def required_error_buffer(samples_per_insert: float, insert_batch: int, sample_batch: int) -> float:
    """Smallest rate-limiter error_buffer under which batched inserts of `insert_batch` and samples
    of `sample_batch` items can never both be refused (the limiter would stall for good)."""
    return max(1.0, samples_per_insert, (insert_batch * samples_per_insert + sample_batch) / 2.0)


# bus.max_message_size, when not 0 (Zenoh's default), must fit the largest message the run may send: a
# weights message of protocol.MAX_WEIGHT_ELEMENTS float32 (64 MiB) plus 1 MiB for its header and names.
# Anything smaller lets the learner publish weights that every link drops (and below 1024 no session opens).
MIN_MESSAGE_SIZE = 4 * (1 << 24) + (1 << 20)


def training_seeds(c: RunConfig) -> list[tuple[int, int]]:
    """[lo, hi) ranges of the scene seeds a run trains on: the actors' (seed * 10 000 + actor * 100 + env) and the
    local runner's (seed * 100 000 + env); every later episode draws from its env's own stream, not a seed number."""
    return [(c.seed * 10_000, c.seed * 10_000 + 100 * max(1, c.actors) + c.actor.envs_per_actor),
            (c.seed * 100_000, c.seed * 100_000 + max(c.teacher.n_envs, c.distill.n_envs))]


def _overlaps(ranges: list[tuple[int, int]], b: tuple[int, int]) -> bool:
    return any(a[0] < b[1] and b[0] < a[1] for a in ranges)


def _validate(c: RunConfig) -> None:
    """Every rule in one place: ranges per field and the rules that tie fields together."""
    from common.agent.types import MAX_N_STEPS
    from common.wire.protocol import MAX_BATCH

    def rng(name: str, value, lo=None, hi=None):
        ok = (lo is None or value >= lo) and (hi is None or value <= hi)
        span = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        return ok, f"{name} = {value!r} is out of range; allowed: {span}"

    def choice(name: str, value, allowed):
        return value in allowed, f"{name} = {value!r} is not allowed; one of {list(allowed)}"

    e, a, r, lr, t, sv = c.env, c.actor, c.replay, c.learner, c.teacher, c.supervisor
    g, ev, d = c.agent, c.eval, c.distill
    request = g.batch_size * lr.batches_per_query
    need_eb = required_error_buffer(g.samples_per_insert, a.publish_batch, request)
    checks = [
        choice("env.morphology", e.morphology, MORPHOLOGIES),
        choice("env.obs_mode", e.obs_mode, OBS_MODES),
        (not g.asymmetric or e.obs_mode == "depth",
         "agent.asymmetric = true needs env.obs_mode = \"depth\": in state mode the actor already sees the state"),
        (c.listen.startswith("tls/") == c.bus.secure,
         f"listen = {c.listen!r} and bus.secure = {c.bus.secure}: a secure bus listens on tls/... only, "
         "a plain one on tcp/..."),
        (c.bus.max_message_size == 0 or c.bus.max_message_size >= MIN_MESSAGE_SIZE,
         f"bus.max_message_size = {c.bus.max_message_size!r} is too small: 0 (Zenoh's default) or at least "
         f"{MIN_MESSAGE_SIZE} bytes (a full weights message, 64 MiB, and its header)"),
        (min(e.depth_shape) >= 16 and all(v % 16 == 0 for v in e.depth_shape),
         f"env.depth_shape = {list(e.depth_shape)} must be positive multiples of 16 (the encoder's stride)"),
        (0.05 <= e.gap_width[0] <= e.gap_width[1], f"env.gap_width = {list(e.gap_width)} needs 0.05 <= min <= max"),
        rng("env.max_episode_steps", e.max_episode_steps, 1),
        rng("env.start_curriculum", e.start_curriculum, 0.0, 1.0),
        rng("env.collision_penalty", e.collision_penalty, 0.0),
        rng("env.time_penalty", e.time_penalty, 0.0),
        rng("env.squeeze_cost", e.squeeze_cost, 0.0),
        rng("env.heading_penalty", e.heading_penalty, 0.0),
        rng("env.lateral_weight", e.lateral_weight, 1.0),
        rng("actors", c.actors, 0, r.max_actors),
        rng("stats_interval_s", c.stats_interval_s, 0.05),
        rng("actor.envs_per_actor", a.envs_per_actor, 1, 256),
        rng("actor.publish_batch", a.publish_batch, 1, MAX_BATCH),
        rng("actor.publish_interval_s", a.publish_interval_s, 0.01),
        rng("agent.noise_sigma", g.noise_sigma, 0.0),
        rng("agent.n_step", g.n_step, 1, MAX_N_STEPS),
        rng("actor.torch_threads", a.torch_threads, 1),
        rng("actor.nice", a.nice, 0, 19),
        rng("actor.resend_buffer", a.resend_buffer, a.publish_batch),
        rng("replay.commit_interval_s", r.commit_interval_s, 0.01, 60.0),
        rng("replay.actor_expiry_s", r.actor_expiry_s, 1.0),
        rng("replay.max_actors", r.max_actors, 1, 65536),
        rng("replay.max_rows_per_s_per_actor", r.max_rows_per_s_per_actor, 0.0),
        rng("replay.max_share_per_actor", r.max_share_per_actor, 0.0, 1.0),
        rng("supervisor.max_restarts", sv.max_restarts, 1),
        rng("supervisor.restart_window_s", sv.restart_window_s, 1.0),
        rng("agent.capacity", g.capacity, 1),
        rng("agent.min_size_to_sample", g.min_size_to_sample, 1, g.capacity),
        rng("agent.samples_per_insert", g.samples_per_insert, 1e-6),
        rng("replay.max_sample_batch", r.max_sample_batch, 1, MAX_BATCH),
        (r.snapshot_interval_s == 0 or r.snapshot_interval_s >= 1.0,
         f"replay.snapshot_interval_s = {r.snapshot_interval_s} is out of range; allowed: 0 (off) or >= 1"),
        (g.error_buffer >= need_eb,
         f"agent.error_buffer = {g.error_buffer} is too small: the limiter needs >= {need_eb} for "
         f"samples_per_insert {g.samples_per_insert}, actor.publish_batch {a.publish_batch} and sample requests "
         f"of {request} (agent.batch_size x learner.batches_per_query), or it stalls for good"),
        (request <= r.max_sample_batch,
         f"agent.batch_size x learner.batches_per_query = {request} exceeds replay.max_sample_batch = "
         f"{r.max_sample_batch} (at most {MAX_BATCH}, the protocol's limit)"),
        rng("agent.batch_size", g.batch_size, 1, MAX_BATCH),
        rng("learner.prefetch", lr.prefetch, 1, 64),
        rng("learner.batches_per_query", lr.batches_per_query, 1, 64),
        rng("learner.publish_every", lr.publish_every, 1),
        (lr.checkpoint_interval_s == 0 or lr.checkpoint_interval_s >= 1.0,
         f"learner.checkpoint_interval_s = {lr.checkpoint_interval_s} is out of range; allowed: 0 (off) or >= 1"),
        rng("learner.log_every", lr.log_every, 1),
        rng("learner.weights_queries_per_s", lr.weights_queries_per_s, 0.01),
        choice("learner.weights_dtype", lr.weights_dtype, ("float32", "float16")),
        (lr.device in ("cpu", "cuda") or lr.device.startswith("cuda:"),
         f"learner.device = {lr.device!r} is not allowed; cpu, cuda or cuda:N"),
        rng("teacher.n_envs", t.n_envs, 1, 256),
        rng("teacher.steps", t.steps, 1),
        rng("teacher.eval_every", t.eval_every, 1),
        rng("teacher.torch_threads", t.torch_threads, 1),
        rng("eval.episodes", ev.episodes, 1),
        rng("eval.n_envs", ev.n_envs, 1, 256),
        rng("eval.seed", ev.seed, 0, (1 << 31) - 1),
        rng("eval.max_episode_steps", ev.max_episode_steps, 0),
        rng("evaluator.every_s", c.evaluator.every_s, 1.0),
        rng("evaluator.episodes", c.evaluator.episodes, 1, 100_000),
        rng("evaluator.seed", c.evaluator.seed, 0, (1 << 31) - 1),
        rng("evaluator.max_episode_steps", c.evaluator.max_episode_steps, 0),
        rng("evaluator.nice", c.evaluator.nice, 0, 19),
        rng("evaluator.torch_threads", c.evaluator.torch_threads, 1),
        rng("evaluator.max_cpu_share", c.evaluator.max_cpu_share, 0.01, 1.0),
        rng("actor.weights_period_s", a.weights_period_s, 0.0),
        (not a.weights_pull or a.weights_period_s * lr.weights_queries_per_s >= 1.0,
         f"actor.weights_pull needs actor.weights_period_s >= 1 / learner.weights_queries_per_s = "
         f"{1.0 / lr.weights_queries_per_s:g} s (the learner refuses queries more often than that), got "
         f"{a.weights_period_s:g}"),
        (not _overlaps(training_seeds(c), (c.evaluator.seed, c.evaluator.seed + c.evaluator.episodes)),
         f"evaluator.seed = {c.evaluator.seed}: its {c.evaluator.episodes} scenes overlap the run's training seeds "
         f"{list(training_seeds(c))}; pick a block outside them"),
        rng("distill.rounds", d.rounds, 1),
        rng("distill.steps_per_round", d.steps_per_round, 1),
        rng("distill.n_envs", d.n_envs, 1, 256),
        rng("distill.beta", d.beta, 0.0, 1.0),
        rng("distill.lr", d.lr, 1e-9),
        rng("distill.epochs", d.epochs, 1),
        rng("supervisor.restart_backoff_s", sv.restart_backoff_s, 0.0),
        rng("supervisor.stop_timeout_s", sv.stop_timeout_s, 1.0),
        (c.run.isascii() and all(ch.isalnum() or ch in "-_" for ch in c.run) and 0 < len(c.run) <= 64,
         f"run = {c.run!r} must be 1-64 ASCII letters, digits, - or _"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)


def save_config(config: RunConfig, folder: Path | str) -> Path:
    """Write `config` as `folder`/config.toml (RunPaths), whole or not at all: a kill or a full disk
    mid-write leaves the previous file, never a truncated one that `--resume` refuses."""
    from common.persist import atomic_write

    path = RunPaths(Path(folder)).config
    path.parent.mkdir(parents=True, exist_ok=True)
    text = to_toml(config)
    atomic_write(path, lambda tmp: tmp.write_text(text), keep_previous=False)
    return path


def to_toml(config: RunConfig) -> str:
    """TOML text of the config (round-trips through `load_config`)."""
    top, tables = [], []
    for f in fields(config):
        value = getattr(config, f.name)
        if is_dataclass(value):
            body = "\n".join(f"{k} = {_toml_value(v)}" for k, v in dataclasses.asdict(value).items())
            tables.append(f"[{f.name}]\n{body}\n")
        else:
            top.append(f"{f.name} = {_toml_value(value)}")
    return "\n".join(top) + "\n\n" + "\n".join(tables)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
