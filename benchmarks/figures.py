"""MAC's throughput side by side with bare in-process loops and Stable-Baselines3 DDPG (`mac bench` prints it).

    from benchmarks.figures import FULL, run_bench
    results = run_bench(load_config(None), FULL, progress=lambda phase, phases: print(phase))

Every figure is measured in this one run, so ratios compare like with like on a noisy machine:
1. actor: bare loop (env step + encode + actor forward) vs the actor service publishing to a replay
2. learner: bare DDPG updates on an in-memory batch vs the learner fed by the replay over Zenoh
3. replay: ingest from several publishers, and sampled batches of 64 per second, at 10 k and 500 k
4. SB3 DDPG on the same env, encoder, nets, hyperparameters and update-to-data ratio
5. scaling: the whole system with 1, 2 and 4 actors, and with several envs per actor (batched encoding)
6. what durability and security cost: the replay with its log on vs off, the whole system over mutual TLS
   vs plain TCP, each pair taken in turns (A B A B) so that the machine's drift falls on both sides
7. the system limit: the bare env step, encode and update, measured before and after the system runs, and
   where each layout's cores went against it (`cpu_gap`: each service's CPU from /proc, ms an env step)
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from common.agent.spec import OBS_DIM
from common.agent.types import ACT_DIM
from common.config import RunConfig, to_toml
from common.sim.registration import ENV_ID
from common.stats import number
from common.wire import bus, protocol

log = logging.getLogger("benchmarks")


# ----------------------------------------------------------------------------- bare loops
def _encoded_env(config: RunConfig):
    import gymnasium as gym

    from common.nets.vae import DepthEncoder

    env = gym.make(ENV_ID, morphology=config.env.morphology, depth_shape=config.env.depth_shape,
                   max_episode_steps=config.env.max_episode_steps)
    encoder = DepthEncoder.load(config.actor.vae_path or None)
    return env, encoder


def bare_actor_steps_per_s(config: RunConfig, steps: int) -> float:
    """The actor service's own core (env step + encode + actor forward + noise + transition rows) in
    one process: what the actor service does minus the bus."""
    import torch

    from common.agent.actor import ActorCore, NetPolicy, Noise

    torch.set_num_threads(1)
    env, encoder = _encoded_env(config)
    ag = config.agent
    policy = NetPolicy(OBS_DIM, ACT_DIM, ag.hidden)
    rng = np.random.default_rng(0)
    core = ActorCore([env], encoder.policy_obs, policy, Noise(ag.noise, ag.noise_sigma, ag.ou_theta, 1, rng), rng,
                     n_step=ag.n_step, gamma=ag.gamma)
    policy.load(1, {k: v.numpy() for k, v in policy.net.state_dict().items()})  # act with the net, not uniformly
    core.reset([0])
    for _ in range(10):
        core.step()
    t0 = time.perf_counter()
    for _ in range(steps):
        core.step()
    rate = steps / (time.perf_counter() - t0)
    core.close()
    return rate


def bare_env_and_encode(config: RunConfig, steps: int, batch: int = 64) -> dict:
    """The two costs of an env step that no actor can avoid: the env step alone (physics, controller, depth
    render; exploration-sized actions, resets included) and encoding, per image, in batches of `batch`."""
    import torch

    torch.set_num_threads(1)
    env, encoder = _encoded_env(config)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    frames = [obs]
    for _ in range(10):
        env.step(np.zeros(ACT_DIM, np.float32))
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(rng.normal(0.0, config.agent.noise_sigma, ACT_DIM).astype(np.float32))
        if len(frames) < batch:
            frames.append(obs)
        if term or trunc:
            obs, _ = env.reset()
    env_s = (time.perf_counter() - t0) / steps
    images = (frames * (batch // len(frames) + 1))[:batch]
    encoder.policy_obs(images)
    reps = max(3, steps // batch)
    t0 = time.perf_counter()
    for _ in range(reps):
        encoder.policy_obs(images)
    encode_s = (time.perf_counter() - t0) / (reps * batch)
    env.close()
    return {"env_step_ms": 1e3 * env_s, "encode_ms_per_image": 1e3 * encode_s, "encode_batch": batch}


def system_limit(config: RunConfig, parts: dict, bare_updates_per_s: float, cores: int | None = None) -> dict:
    """The arithmetic limit of the whole system on `cores` cores: every env step needs one env step, one
    encoded image and (update-to-data ratio) updates, and nothing else is free either:
    limit = cores / (env step + encode per image + update time x updates per env step)."""
    cores = cores or len(os.sched_getaffinity(0))
    updates_per_step = config.agent.samples_per_insert / config.agent.batch_size
    per_step_ms = parts["env_step_ms"] + parts["encode_ms_per_image"] + 1e3 / bare_updates_per_s * updates_per_step
    return {"cores": cores, "updates_per_env_step": updates_per_step, "per_step_ms": per_step_ms,
            "steps_per_s": cores * 1e3 / per_step_ms}


def cpu_gap(layout: dict, parts: dict, limit: dict) -> dict | None:
    """Where a system layout's cores went, in ms of CPU an env step, against the bare costs `parts` and the
    `system_limit` made of them (both measured next to it): ``bare`` (the limit's per-step cost) plus what the actors
    spent beyond the bare env step and encode, what the learner spent beyond its bare updates at the configured ratio
    (extra updates the limiter let through included), the replay, router and supervisor, the idle cores and the
    rest of the machine (``other``: anything else that ran, and the two windows' misalignment) add up to ``total``,
    the machine's time an env step (cores / env steps per s). ``bare / total`` is the layout's efficiency.
    None when the layout carries no CPU shares (not Linux)."""
    share = layout.get("cpu_share")
    if not share or any(v is None for v in share.values()) or not layout["env_steps_per_s"] > 0:
        return None
    steps, updates = layout["env_steps_per_s"], layout["updates_per_s"]
    env_encode = parts["env_step_ms"] + parts["encode_ms_per_image"]
    total = limit["cores"] * 1e3 / steps
    gap = {
        "bare": limit["per_step_ms"],
        "actors": 1e3 * share["actors"] / steps - env_encode,
        "learner": 1e3 * share["learner"] / steps - (limit["per_step_ms"] - env_encode),
        "services": 1e3 * (share["replay"] + share["router_and_bench"]) / steps,
        "idle": 1e3 * (layout.get("idle_cores") or 0.0) / steps,
    }
    gap["other"] = total - sum(gap.values())
    gap["total"] = total
    gap["learner_ms_per_update"] = 1e3 * share["learner"] / updates if updates > 0 else None
    return gap


def decode_us_per_batch(rows: int = 64, calls: int = 500) -> float:
    """Microseconds to decode one transition message of `rows` rows (validation and CRC included)."""
    payload = protocol.encode_transitions("a0", synthetic_batch(rows))
    for _ in range(50):
        protocol.decode_transitions(payload, OBS_DIM, ACT_DIM)
    t0 = time.perf_counter()
    for _ in range(calls):
        protocol.decode_transitions(payload, OBS_DIM, ACT_DIM)
    return (time.perf_counter() - t0) / calls * 1e6


def synthetic_batch(n: int, seed: int = 0) -> protocol.TransitionBatch:
    rng = np.random.default_rng(seed)
    b = protocol.TransitionBatch.zeros(n, OBS_DIM)
    b.obs[:] = rng.normal(size=b.obs.shape)
    b.next_obs[:] = rng.normal(size=b.obs.shape)
    b.action[:] = rng.uniform(-1, 1, b.action.shape)
    b.reward[:] = rng.normal(size=n)
    b.episode_id[:] = np.arange(n)
    return b


def bare_learner_updates_per_s(config: RunConfig, updates: int) -> float:
    import torch

    from common.agent.learner import DDPG

    torch.set_num_threads(config.learner.torch_threads)
    torch.set_flush_denormal(True)  # as the learner service does
    ddpg = DDPG(OBS_DIM, ACT_DIM, config.agent, device=config.learner.device, seed=0)
    batch = synthetic_batch(64)
    for _ in range(10):
        ddpg.update(batch)
    t0 = time.perf_counter()
    for _ in range(updates):
        ddpg.update(batch)
    return updates / (time.perf_counter() - t0)


# ------------------------------------------------------------------------- service runs
class ServiceRun:
    """Some of the run's services as real processes behind a router in this process."""

    def __init__(self, base: RunConfig, layout: list[tuple[str, str]], tmp: Path, name: str, secure: bool = False,
                 **sections):
        from common.runtime.supervisor import Supervisor

        listen = bus.free_tls_endpoint() if secure else bus.free_tcp_endpoint()
        cfg = replace(base, run=name, run_dir=str(tmp), listen=listen, stats_interval_s=0.5,
                      bus=replace(base.bus, secure=secure, certs=""))
        if secure:  # mutual TLS and default-deny access control, certificates in the run folder
            from common.wire.certs import make_certs

            make_certs(cfg.cert_dir, [sid for s, sid in layout if s == "actor"], run=name)
        for section, values in sections.items():
            cfg = replace(cfg, **{section: replace(getattr(cfg, section), **values)})
        cfg.path.mkdir(parents=True, exist_ok=True)
        self.config_file = cfg.paths.config
        self.config_file.write_text(to_toml(cfg))
        self.config = cfg
        self.sup = Supervisor(cfg, self.config_file, resume=False, layout=layout)

    def __enter__(self) -> ServiceRun:
        self.sup.start()
        deadline = time.monotonic() + 120
        while not self.sup.all_alive():
            if time.monotonic() > deadline:
                raise RuntimeError(f"services did not come up; logs in {self.config.path / 'logs'}")
            time.sleep(0.1)
        return self

    def __exit__(self, *exc) -> None:
        self.sup.stop()

    def stats(self, service: str, sid: str = "0") -> dict:
        return self.sup.snapshot_stats().get((service, sid), {})

    def wait(self, predicate, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.1)
        raise RuntimeError("benchmark condition not reached in time")

    def window(self, seconds: float, fields: dict) -> dict:
        """Rates over a window (fields: name -> (service, id, counter)), from the counters and the
        publish times of two stats messages at least `seconds` apart, so a window no longer than the
        stats interval cannot read the same message twice."""
        def read():
            out = {}
            for k, (s, i, c) in fields.items():
                st = self.stats(s, i)
                out[k] = (float(number(st, c)), float(number(st, "time")))
            return out

        a = read()
        time.sleep(seconds)
        self.wait(lambda: all(read()[k][1] >= a[k][1] + seconds for k in fields), seconds + 30)
        b = read()
        return {k: (b[k][0] - a[k][0]) / (b[k][1] - a[k][1]) for k in fields}


def actor_service_steps_per_s(base: RunConfig, tmp: Path, seconds: float) -> float:
    with ServiceRun(base, [("replay", "0"), ("actor", "0")], tmp, "bench-actor", replay={"snapshot_interval_s": 0.0},
                    agent={"error_buffer": 1e12}) as run:
        run.wait(lambda: number(run.stats("actor"), "env_steps") > 20)
        return run.window(seconds, {"steps": ("actor", "0", "env_steps")})["steps"]


def fill_replay(run: ServiceRun, total: int, batch: int = 256) -> None:
    """Publish `total` synthetic transitions and wait until the replay holds them (the session stays
    open until then: closing it right after the last put could drop what is still queued)."""
    import zenoh

    keys = protocol.Keys(run.config.run)
    start = int(number(run.stats("replay"), "total_inserted"))
    n = -(-total // batch)
    with bus.open_session(mode="client", connect=[run.config.listen]) as s:
        pub = s.declare_publisher(keys.transitions("fill"), congestion_control=zenoh.CongestionControl.BLOCK)
        bus.wait_matched(pub, keys.transitions("fill"))  # else the first puts can be lost: a stalled bench
        payload = protocol.encode_transitions("fill", synthetic_batch(batch))
        for _ in range(n):
            pub.put(payload)
        run.wait(lambda: number(run.stats("replay"), "total_inserted") >= start + n * batch, 300)


# The replay's per-actor admission (rows/s, share of a full buffer) off: the synthetic publishers are few
# and fast on purpose, to measure what the replay itself can take.
OPEN_ADMISSION = {"max_rows_per_s_per_actor": 0.0, "max_share_per_actor": 1.0}


def learner_service_updates_per_s(base: RunConfig, tmp: Path, seconds: float) -> dict:
    no_limit = {"error_buffer": 1e12, "min_size_to_sample": 1000}
    with ServiceRun(base, [("replay", "0")], tmp, "bench-learner",
                    replay={"snapshot_interval_s": 0.0, **OPEN_ADMISSION},
                    agent=no_limit, learner={"checkpoint_interval_s": 0.0}) as run:
        fill_replay(run, 10_000)
        run.sup.add_child("learner", "0")
        run.wait(lambda: number(run.stats("learner"), "updates") > 50)
        return run.window(seconds, {"updates": ("learner", "0", "updates")})


def replay_figures(base: RunConfig, tmp: Path, seconds: float, stored: int, publishers: int = 3,
                   durable_log: bool = True, sample: bool = True) -> dict:
    """Ingest from `publishers` threads, then (`sample`) sampled batches of 64 with 16 queries in flight.
    `durable_log=False`: the replay without its append-only log (what durability costs)."""
    no_limit = {"error_buffer": 1e15, "min_size_to_sample": 64, "capacity": max(stored, 10_000)}
    name = f"bench-replay-{stored}" + ("" if durable_log else "-nolog")
    with ServiceRun(base, [("replay", "0")], tmp, name,
                    replay={"snapshot_interval_s": 0.0, "log": durable_log, **OPEN_ADMISSION},
                    agent=no_limit) as run:
        fill_replay(run, stored)
        # Ingest: publishers stream batches of 256 for `seconds`.
        stop = threading.Event()

        def publish(i):
            keys = protocol.Keys(run.config.run)
            with bus.open_session(mode="client", connect=[run.config.listen]) as s:
                import zenoh

                pub = s.declare_publisher(keys.transitions(f"p{i}"),
                                          congestion_control=zenoh.CongestionControl.BLOCK)
                payload = protocol.encode_transitions(f"p{i}", synthetic_batch(256, i))
                while not stop.is_set():
                    pub.put(payload)

        threads = [threading.Thread(target=publish, args=(i,), daemon=True) for i in range(publishers)]
        for t in threads:
            t.start()
        time.sleep(0.5)
        w = run.window(seconds, {"inserts": ("replay", "0", "total_inserted"),
                                 "log_wait": ("replay", "0", "log_wait_s")})
        ingest = w["inserts"]
        stop.set()
        for t in threads:
            t.join(10)
        # log_wait_share: the share of the window the replay's ingest waited for the disk (the log's writer behind)
        out = {"inserts_per_s": ingest, "log_direct": bool(run.stats("replay").get("log_direct")),
               "log_wait_share": w["log_wait"]}
        if sample:
            out["sampled_batches_per_s"] = _sample_rate(run.config.listen, run.config.run, seconds)
    return out


def _sample_rate(endpoint: str, run: str, seconds: float, in_flight: int = 16) -> float:
    import zenoh

    keys = protocol.Keys(run)
    done = threading.Semaphore(0)
    got = [0]
    with bus.open_session(mode="client", connect=[endpoint]) as s:
        q = s.declare_querier(keys.replay_sample, timeout=5.0)
        payload = protocol.encode_sample_request(64, 1)

        def on_reply(reply):
            if reply.ok is not None:
                protocol.decode_sample_reply(reply.ok.payload.to_bytes(), OBS_DIM, ACT_DIM)
                got[0] += 1

        def issue():
            q.get(handler=zenoh.handlers.Callback(on_reply, done.release, indirect=False), payload=payload)

        for _ in range(in_flight):
            issue()
        t0 = time.monotonic()
        start_count = None
        while time.monotonic() - t0 < seconds + 0.5:
            done.acquire(timeout=5.0)
            if start_count is None and time.monotonic() - t0 > 0.5:
                start_count, t_start = got[0], time.monotonic()
            issue()
        rate = (got[0] - (start_count or 0)) / (time.monotonic() - t_start)
        for _ in range(in_flight):
            done.acquire(timeout=5.0)
        q.undeclare()
    return rate


_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_seconds(pid: int | None) -> float | None:
    """User + system CPU seconds of a process so far, every thread (/proc; None where there is none)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / _TICK


def cpu_by_name(pids: dict[str, list[int | None]]) -> dict[str, float | None]:
    """`cpu_seconds` summed over each name's processes (None if one of them cannot be read)."""
    out = {}
    for name, ps in pids.items():
        vals = [cpu_seconds(p) for p in ps]
        out[name] = None if any(v is None for v in vals) else sum(vals)
    return out


def _roles(run: ServiceRun) -> dict[str, list[int | None]]:
    """The processes of a system run by role: the bench's own process hosts the router and the supervisor."""
    out: dict[str, list[int | None]] = {"actors": [], "learner": [], "replay": [], "router_and_bench": [os.getpid()]}
    for c in run.sup.children:
        out.setdefault("actors" if c.service == "actor" else c.service, []).append(c.pid)
    return out


def _cpu_shares(a: dict[str, float | None], b: dict[str, float | None], seconds: float) -> dict[str, float | None]:
    """Each role's share of a core between two `cpu_by_name` readings `seconds` apart (None if a process of it
    could not be read at either end, gone or restarted in between, or its count went back: another process)."""
    return {role: None if a[role] is None or b[role] is None or b[role] < a[role] else (b[role] - a[role]) / seconds
            for role in a}


def _cpu_counters() -> tuple[int, int] | None:
    """(idle + iowait, all) jiffies of the machine from /proc/stat; None where there is none (not Linux)."""
    try:
        with open("/proc/stat") as f:
            t = [int(x) for x in f.readline().split()[1:9]]
    except OSError:
        return None
    return t[3] + t[4], sum(t)


def system_figures(base: RunConfig, tmp: Path, actors: int, seconds: float, secure: bool = False,
                   envs_per_actor: int | None = None, error_buffer: float | None = None) -> dict:
    """The whole program (replay, learner, N actors of `envs_per_actor` envs each, default the config's) at
    its configured update-to-data ratio (`secure`: over mutual TLS with access control). `error_buffer`: the
    limiter's window, default a narrow one."""
    envs = envs_per_actor or base.actor.envs_per_actor
    layout = [("replay", "0"), ("learner", "0")] + [("actor", str(i)) for i in range(actors)]
    # A narrow limiter window, so that the measured window runs at the configured update-to-data ratio.
    ag = base.agent
    narrow = error_buffer or max(ag.samples_per_insert * base.actor.publish_batch * 2, 4 * ag.batch_size)
    name = f"bench-system-{actors}x{envs}" + ("-tls" if secure else "")
    with ServiceRun(base, layout, tmp, name, secure=secure, actor={"envs_per_actor": envs},
                    replay={"snapshot_interval_s": 0.0}, agent={"error_buffer": narrow, "min_size_to_sample": 500},
                    learner={"checkpoint_interval_s": 0.0}) as run:
        run.wait(lambda: number(run.stats("learner"), "updates") > 20, 240)
        fields = {f"a{i}": ("actor", str(i), "env_steps") for i in range(actors)}
        fields.update(updates=("learner", "0", "updates"), inserts=("replay", "0", "total_inserted"),
                      sampled=("replay", "0", "total_sampled"), learner_wait=("learner", "0", "wait_s"))
        # the share of the window each side waited for the other (the limiter): the learner for rows, the actors
        # for the learner (throttled) or for the replay's durable marks (blocked)
        for c, counter in (("t", "throttled_s"), ("b", "blocked_s")):
            fields.update({f"{c}{i}": ("actor", str(i), counter) for i in range(actors)})
        roles = _roles(run)
        cpu_before, t_before = cpu_by_name(roles), time.monotonic()
        before = _cpu_counters()
        w = run.window(seconds, fields)
        after = _cpu_counters()
        cpu_after, t_after = cpu_by_name(roles), time.monotonic()
        # the machine's idle cores over about the window: what no process used
        idle = (len(os.sched_getaffinity(0)) * (after[0] - before[0]) / max(1, after[1] - before[1])
                if before and after else None)
        lrn = run.stats("learner")
        steps = sum(w[f"a{i}"] for i in range(actors))
        return {
            "actors": actors,
            "envs_per_actor": envs,
            "env_steps_per_s": steps,
            "updates_per_s": w["updates"],
            # what the limiter held over the window (configured: samples_per_insert / batch_size)
            "updates_per_env_step": w["updates"] / max(1e-9, steps),
            "replay_inserts_per_s": w["inserts"],
            "replay_samples_per_s": w["sampled"],
            "idle_cores": idle,
            "policy_lag_mean": lrn.get("lag_mean"),
            "policy_lag_max": lrn.get("lag_max"),
            "learner_wait_share": w["learner_wait"],
            "actor_throttled_share": sum(w[f"t{i}"] for i in range(actors)) / actors,
            "actor_blocked_share": sum(w[f"b{i}"] for i in range(actors)) / actors,
            # each role's share of a core over about the window (/proc): the actors together, the learner, the
            # replay, and this process (the router, the supervisor, the stats reader)
            "cpu_share": _cpu_shares(cpu_before, cpu_after, t_after - t_before),
        }


# ------------------------------------------------------------------------------------ SB3
def sb3_figures(config: RunConfig, steps: int, learning_starts: int) -> dict:
    """SB3 DDPG on the same frozen-encoder observation, nets, hyperparameters and update-to-data ratio."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DDPG as SB3DDPG
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.noise import NormalActionNoise

    torch.set_num_threads(1)
    env, encoder = _encoded_env(config)

    class Encoded(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)

        def observation(self, obs):
            return encoder.policy_obs([obs])[0]

    lc = config.agent
    utd = lc.samples_per_insert / lc.batch_size  # updates per env step
    train_freq = max(1, round(1 / utd)) if utd <= 1 else 1
    gradient_steps = max(1, round(utd)) if utd > 1 else 1

    class Clock(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t0 = None

        def _on_step(self) -> bool:
            if self.num_timesteps == learning_starts:
                self.t0 = time.perf_counter()
            return True

    model = SB3DDPG(
        "MlpPolicy", Encoded(env), learning_rate=lc.actor_lr, buffer_size=lc.capacity,
        learning_starts=learning_starts, batch_size=lc.batch_size, tau=lc.tau, gamma=lc.gamma,
        train_freq=train_freq, gradient_steps=gradient_steps,
        action_noise=NormalActionNoise(np.zeros(ACT_DIM), lc.noise_sigma * np.ones(ACT_DIM)),
        policy_kwargs=dict(net_arch=list(lc.hidden)), seed=0, device=config.learner.device, verbose=0,
    )
    # SB3 has one learning-rate schedule for both nets (speed does not depend on it); the critic's
    # weight decay is Table 1's, as in MAC's learner.
    for group in model.critic.optimizer.param_groups:
        group["weight_decay"] = lc.critic_weight_decay
    model.set_logger(Logger(None, []))  # SB3's default logger makes a folder in /tmp for every model
    clock = Clock()
    model.learn(total_timesteps=learning_starts + steps, callback=clock)
    elapsed = time.perf_counter() - clock.t0
    env.close()
    return {"env_steps_per_s": steps / elapsed, "updates_per_s": steps * utd / elapsed,
            "train_freq": train_freq, "gradient_steps": gradient_steps}


# ---------------------------------------------------------------------------------- budgets
@dataclass(frozen=True)
class Budget:
    window_s: float  # measuring window of each service figure
    steps: int  # bare-loop steps / updates, SB3 steps after learning starts
    stored: tuple[int, int]  # replay sizes for the "does cost grow with size" pair
    layouts: tuple[tuple[int, int], ...]  # whole-system runs: (actors, envs per actor)
    secure_layout: tuple[int, int]  # the layout measured over mutual TLS against plain TCP (one of `layouts`)
    name: str
    rounds: int = 2  # A/B figures (log on/off, TCP/mTLS) are measured A B A B ... this many times each

    def __post_init__(self) -> None:
        if self.secure_layout not in self.layouts:
            raise ValueError(f"secure_layout {self.secure_layout} must be one of the layouts {self.layouts}")
        if self.rounds < 1:
            raise ValueError(f"rounds: expected >= 1, got {self.rounds}")


# 2 x 8 since 2026-12-22: in turns against 2 x 4 it stepped 8-15 % faster in four rounds of five (encoding 8 images
# at once costs 1.09 ms an image against 1.26 at 4; docs/bench-2026-12-22/ab/layouts.jsonl).
FULL = Budget(15.0, 1500, (10_000, 500_000), ((1, 1), (2, 1), (4, 1), (2, 2), (2, 4), (2, 8)), (2, 4), "full")
# Quick: 10 s windows (4 s ones did not repeat) and the layout that matters here, two actors of four batched
# envs (the best on 2 cores); the others are left to the full run.
QUICK = Budget(10.0, 1000, (10_000, 100_000), ((2, 4),), (2, 4), "quick")
TINY = Budget(1.0, 20, (1_000, 4_000), ((1, 1),), (1, 1), "tiny", rounds=1)  # the benchmark's own tests


def _mean(records: list[dict]) -> dict:
    """Field-wise mean of figure records: floats averaged over the records that have them, anything else
    taken from the first."""
    out = dict(records[0])
    for k, v in out.items():
        if isinstance(v, float):
            vals = [r[k] for r in records if r.get(k) is not None]
            out[k] = sum(vals) / len(vals)
    return out


def run_bench(config: RunConfig, budget: Budget, progress=None) -> dict:
    """Every figure of `budget`; `progress(phase_name, phases)` is called as each of the phases begins."""
    window, steps, rounds = budget.window_s, budget.steps, budget.rounds
    small, large = budget.stored
    tmp = Path(tempfile.mkdtemp(prefix="mac-bench-"))
    results: dict = {"budget": budget.name, "date": time.strftime("%Y-%m-%d"), "window_s": window,
                     "replay_sizes": [small, large], "rounds": rounds,
                     "actor_nice": config.actor.nice}  # the actors' niceness in the system runs
    bare: dict = {"parts": [], "updates": []}  # measured before and after the system runs

    def bare_parts():
        bare["parts"].append(bare_env_and_encode(config, steps))
        bare["updates"].append(bare_learner_updates_per_s(config, steps))

    def durability():  # log on, off, on, off, ...: the machine's drift falls on both sides alike
        on, off = [], []
        for k in range(rounds):
            on.append(replay_figures(config, tmp, window / 2, small, sample=k == 0))
            off.append(replay_figures(config, tmp, window / 2, small, durable_log=False, sample=False))
        results.update(replay_small=_mean(on), replay_small_nolog=_mean(off),
                       durability_runs={"log": on, "no_log": off})

    n_sec, envs_sec = budget.secure_layout
    layouts = sorted(budget.layouts, key=lambda layout: layout == budget.secure_layout)  # that one last

    def system(n: int, envs: int, secure: bool = False) -> dict:
        return system_figures(config, tmp, n, window, secure=secure, envs_per_actor=envs)

    def security():  # TCP (the last layout run), TLS, TCP, TLS, ...
        tcp = [next(r for r in results["scaling"] if (r["actors"], r["envs_per_actor"]) == budget.secure_layout)]
        tls = [system(n_sec, envs_sec, secure=True)]
        for _ in range(rounds - 1):
            tcp.append(system(n_sec, envs_sec))
            tls.append(system(n_sec, envs_sec, secure=True))
        results.update(secure=_mean(tls), secure_plain=_mean(tcp), security_runs={"tcp": tcp, "tls": tls})

    phases = [
        ("bare actor", lambda: results.update(bare_actor_steps_per_s=bare_actor_steps_per_s(config, steps))),
        ("actor service", lambda: results.update(
            actor_service_steps_per_s=actor_service_steps_per_s(config, tmp, window))),
        ("bare env + encode, bare learner", bare_parts),
        ("decode", lambda: results.update(decode_us_per_batch64=decode_us_per_batch(64))),
        ("learner service", lambda: results.update(
            learner_service_updates_per_s=learner_service_updates_per_s(config, tmp, window)["updates"])),
        (f"replay small, log on / off, {rounds} each", durability),
        ("replay large", lambda: results.update(replay_large=replay_figures(config, tmp, window / 2, large))),
        ("sb3", lambda: results.update(sb3=sb3_figures(config, steps, min(200, 10 * steps)))),
    ]
    # Each layout between two bare measurements: its limit is the mean of those two (the machine drifts by tens of
    # per cent within a bench; a limit from the bench's ends alone let one layout read 1.03 of it).
    adjacent: list[int] = []  # for each layout, the index of the bare measurement before it

    def system_layout(n: int, envs: int) -> None:
        adjacent.append(len(bare["parts"]) - 1)
        results.setdefault("scaling", []).append(system(n, envs))

    phases.append(("bare env + encode, bare learner (before the system runs)", bare_parts))
    for n, envs in layouts:
        phases.append((f"system {n}x{envs}", lambda n=n, envs=envs: system_layout(n, envs)))
        phases.append((f"bare env + encode, bare learner (after {n}x{envs})", bare_parts))
    # What security costs: the same system over mutual TLS + access control and over plain TCP, in turns.
    phases.append((f"system {n_sec}x{envs_sec} over mTLS / TCP, {rounds} each", security))
    phases.append(("bare env + encode, bare learner (again)", bare_parts))
    try:
        for name, fn in phases:
            if progress is not None:
                progress(name, len(phases))
            log.info("bench: %s", name)
            fn()
    finally:  # the replay floods leave gigabytes of log there
        shutil.rmtree(tmp, ignore_errors=True)
    for layout, i in zip(results["scaling"], adjacent, strict=True):  # against the bare costs next to it
        near_parts, near_updates = _mean(bare["parts"][i:i + 2]), sum(bare["updates"][i:i + 2]) / 2
        near = system_limit(config, near_parts, near_updates)
        layout.update(limit_steps_per_s=near["steps_per_s"], efficiency=layout["env_steps_per_s"] / near["steps_per_s"],
                      cpu_gap_ms_per_env_step=cpu_gap(layout, near_parts, near))
    results["scaling"].sort(key=lambda r: budget.layouts.index((r["actors"], r["envs_per_actor"])))
    best = max(results["scaling"], key=lambda r: r["env_steps_per_s"])
    closest = max(results["scaling"], key=lambda r: r["efficiency"])
    tls, tcp = results["secure"], results["secure_plain"]
    # The pooled limit: the bare costs over the whole bench (the figure's definition until 2026-12-20).
    parts, updates = _mean(bare["parts"]), sum(bare["updates"]) / len(bare["updates"])
    limit = system_limit(config, parts, updates)
    results.update(
        bare_parts=parts,
        bare_parts_runs=bare["parts"],
        bare_learner_updates_per_s=updates,
        bare_learner_runs=bare["updates"],
        actor_overhead_ratio=results["actor_service_steps_per_s"] / results["bare_actor_steps_per_s"],
        learner_ratio=results["learner_service_updates_per_s"] / updates,
        replay_inserts_per_s=min(results["replay_small"]["inserts_per_s"], results["replay_large"]["inserts_per_s"]),
        replay_samples_per_s=min(results["replay_small"]["sampled_batches_per_s"],
                                 results["replay_large"]["sampled_batches_per_s"]),
        vs_sb3_steps_ratio=best["env_steps_per_s"] / results["sb3"]["env_steps_per_s"],
        durability_ratio=results["replay_small"]["inserts_per_s"] / results["replay_small_nolog"]["inserts_per_s"],
        security_ratio=tls["env_steps_per_s"] / tcp["env_steps_per_s"],
        security_ingest_ratio=tls["replay_inserts_per_s"] / tcp["replay_inserts_per_s"],
        best_actors=best["actors"],
        best_envs_per_actor=best["envs_per_actor"],
        system_limit=limit,
        system_limit_steps_per_s=limit["steps_per_s"],
        # the layout closest to the limit of the cores, each against the bare costs measured next to it
        system_efficiency=closest["efficiency"],
        system_efficiency_layout=[closest["actors"], closest["envs_per_actor"]],
        system_efficiency_pooled=best["env_steps_per_s"] / limit["steps_per_s"],
    )
    return results
