"""Where an actor's step goes beyond env + encode: ActorCore with N envs under cProfile."""

import cProfile
import pstats
import sys
import time

import gymnasium as gym
import numpy as np
import torch

from benchmarks.figures import ACT_DIM, ENV_ID, OBS_DIM
from common.agent.actor import ActorCore, NetPolicy, Noise
from common.config import load_config
from common.nets.vae import DepthEncoder

torch.set_num_threads(1)
cfg = load_config(None)
n = int(sys.argv[1])
steps = int(sys.argv[2])
envs = [
    gym.make(
        ENV_ID,
        morphology=cfg.env.morphology,
        depth_shape=cfg.env.depth_shape,
        max_episode_steps=cfg.env.max_episode_steps,
    )
    for _ in range(n)
]
enc = DepthEncoder.load(None)
ag = cfg.agent
policy = NetPolicy(OBS_DIM, ACT_DIM, ag.hidden)
rng = np.random.default_rng(0)
core = ActorCore(
    envs,
    enc.policy_obs,
    policy,
    Noise(ag.noise, ag.noise_sigma, ag.ou_theta, n, rng),
    rng,
    n_step=ag.n_step,
    gamma=ag.gamma,
)
policy.load(1, {k: v.numpy() for k, v in policy.net.state_dict().items()})
core.reset(list(range(n)))
for _ in range(10):
    core.step()
t0 = time.perf_counter()
for _ in range(steps):
    core.step()
dt = time.perf_counter() - t0
print(f"{n} envs: {1e3 * dt / (steps * n):.3f} ms an env step (no profiler)")
pr = cProfile.Profile()
pr.enable()
for _ in range(steps):
    core.step()
pr.disable()
pstats.Stats(pr).sort_stats("tottime").print_stats(25)
