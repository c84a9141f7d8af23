"""Evaluator service (Acme's evaluator actor): held-out success of the newest weights while the run trains.

    every `every_s` s: take the newest weights -> fly `episodes` scenes from `seed` (normal start, no noise, the
    same envs and input as `mac eval`) -> publish the figures (stats) and the evaluation with its weights
    (`evaluator/result`, for the learner's best.pt) -> append a line to <run>/evaluator/evals.jsonl

The block of scene seeds is fixed (`[evaluator] seed`, checked against the run's training seeds by the config),
so every evaluation flies the same scenes and two evaluations of the same weights give the same figures. It runs
at a lower CPU priority (`nice`: its threads and its session group) with one torch thread, and waits between
evaluations long enough to stay within `max_cpu_share` of one core (a block of timeouts costs more than one of
quick passes).
A restart (`--resume`) reads evals.jsonl back: the best figure and the evaluation count survive it.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
import torch

from common.agent.actor import NetPolicy
from common.agent.evaluate import best_of, better, evaluate
from common.config import RunConfig
from common.nets.vae import DepthEncoder
from common.runtime.priority import lower_own_priority
from common.service import ServiceShell, WeightsClient
from common.sim.registration import MAX_EPISODE_STEPS
from common.stats import StatsBoard, number
from common.wire import protocol
from common.wire.protocol import ACT_DIM

log = logging.getLogger(__name__)

class Stopped(Exception):
    """Raised from the policy when the service is told to stop in the middle of an evaluation (it ends in
    seconds, not after the block's last episode; the unfinished evaluation is not recorded)."""


def held_out_env_kwargs(config: RunConfig) -> dict:
    """What the evaluator's envs differ in from the run's [env]: the normal start, no curriculum, the time limit
    ([evaluator], else [eval], else the registered 1 000 steps, as `mac eval`'s default)."""
    steps = config.evaluator.max_episode_steps or config.eval.max_episode_steps or MAX_EPISODE_STEPS
    return {"start_curriculum": 0.0, "max_episode_steps": steps}


def fly_block(act, config: RunConfig) -> dict:
    """The evaluator's figures for a policy `act(raw observations) -> actions`: `[evaluator] episodes` scenes from
    `[evaluator] seed` (the same scenes every time, so the same weights give the same figures)."""
    ec = config.evaluator
    env_kwargs = held_out_env_kwargs(config)
    s = evaluate(act, lambda: config.env.make(**env_kwargs), ec.episodes, ec.seed, n_envs=1).summary()
    return {"episodes": s["episodes"], "seed": ec.seed, **{k: s[k] for k in (*protocol.EVAL_RATES, "mean_return")},
            "collisions_by_kind": s["collisions_by_kind"]}


def read_evals(path: Path) -> list[dict]:
    """The evaluations recorded so far (a torn last line, from a kill in the middle of a write, is skipped)."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            log.warning("%s: a torn line skipped", path)
    return out


class EvaluatorServer:
    def __init__(self, shell: ServiceShell, config: RunConfig, resume: bool):
        self.shell = shell
        self.config = config
        ec = config.evaluator
        self.every_s, self.episodes, self.seed = ec.every_s, ec.episodes, ec.seed
        self.obs_dim = config.obs_dim
        self.policy = NetPolicy(self.obs_dim, ACT_DIM, config.agent.hidden)
        self.shapes = {k: tuple(v.shape) for k, v in self.policy.net.state_dict().items()}
        self.weights = WeightsClient(shell, self.shapes)
        if config.env.obs_mode == "depth":
            self.encoder = DepthEncoder.load(config.actor.vae_path or None)
            self.obs_fn = self.encoder.policy_obs
        else:
            self.obs_fn = lambda raw: np.stack(raw).astype(np.float32)
        self.evals_file = config.paths.evals
        self.evals_file.parent.mkdir(parents=True, exist_ok=True)
        if not resume:
            self.evals_file.unlink(missing_ok=True)
        history = read_evals(self.evals_file)
        self.evaluations = len(history)
        self.last: dict = history[-1] if history else {}
        self.best: dict = best_of(history) or {}
        self._result_pub = shell.session.declare_publisher(shell.keys.evaluation)
        self._replay = StatsBoard(shell.session, config.run, services="replay", on_reject=shell.reject)
        self.started = time.time()
        self.cpu0 = time.process_time()
        self.eval_cpu_s = 0.0
        self._last_cpu_s = 0.0
        self._tb = self._open_tb(config.paths.tb("evaluator"))

    def _open_tb(self, folder: Path):
        try:
            from torch.utils.tensorboard import SummaryWriter

            return SummaryWriter(str(folder))
        except Exception as exc:  # TensorBoard files are not worth a crash
            log.error("evaluator: no TensorBoard files (%s)", exc)
            return None

    def env_steps(self) -> int:
        return int(number(self._replay.get("replay"), "total_inserted"))

    def act(self, raw: list) -> np.ndarray:
        if self.shell.stop.is_set():
            raise Stopped
        return self.policy.act(self.obs_fn(raw))

    def evaluate_now(self, version: int, env_steps: int) -> dict:
        """Fly the block with the loaded weights; the figures as one record."""
        t0, c0 = time.time(), time.process_time()
        figures = fly_block(self.act, self.config)
        self._last_cpu_s = time.process_time() - c0
        self.eval_cpu_s += self._last_cpu_s
        return {"version": version, "env_steps": env_steps, "time": time.time(), "wall_s": time.time() - self.started,
                "eval_s": time.time() - t0, **figures}

    def record(self, rec: dict, tensors: dict) -> None:
        self.evaluations += 1
        self.last = rec
        if better(rec, self.best or None):
            self.best = rec
        try:
            with open(self.evals_file, "a") as fh:  # one line per evaluation, fsync'ed: the curve survives a kill
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            log.error("evaluator: could not append to %s (%s)", self.evals_file, exc)
        self._result_pub.put(protocol.encode_evaluation(
            rec["version"], rec["episodes"], rec["seed"], rec["env_steps"], rec, tensors))
        if self._tb is not None:
            try:
                for k in ("success_rate", "gap_pass_rate", "collision_rate", "mean_return"):
                    self._tb.add_scalar(f"eval/{k}", rec[k], rec["env_steps"])
                self._tb.add_scalar("eval/best_success_rate", self.best["success_rate"], rec["env_steps"])
                self._tb.flush()
            except Exception as exc:
                log.error("evaluator: TensorBoard write failed (%s)", exc)
                self._tb = None
        log.info("evaluation %d: version %d at %d env steps: success %.2f, gap passes %.2f, collisions %.2f %s "
                 "(best %.2f at version %d)", self.evaluations, rec["version"], rec["env_steps"], rec["success_rate"],
                 rec["gap_pass_rate"], rec["collision_rate"], rec["collisions_by_kind"], self.best["success_rate"],
                 self.best["version"])

    def stats(self) -> dict:
        wall = max(time.time() - self.started, 1e-9)
        out = {"evaluations": self.evaluations, "policy_version": self.weights.version,
               "cpu_share": (time.process_time() - self.cpu0) / wall, "eval_cpu_s": self.eval_cpu_s,
               "episodes_per_eval": self.episodes, "seed": self.seed}
        if self.last:
            out.update({f"eval_{k}": self.last[k] for k in (*protocol.EVAL_RATES, "mean_return", "version",
                                                             "env_steps")})
            out.update({f"eval_hit_{k}": v for k, v in self.last["collisions_by_kind"].items()})
        if self.best:
            out.update(best_success_rate=self.best["success_rate"], best_version=self.best["version"],
                       best_env_steps=self.best["env_steps"])
        return out

    def serve(self) -> None:
        stop = self.shell.stop

        def beat() -> None:  # stats while an evaluation flies (tens of seconds)
            while not stop.wait(self.config.stats_interval_s):
                self.shell.maybe_publish_stats(self.stats)

        threading.Thread(target=beat, name="evaluator-stats", daemon=True).start()
        next_at = time.monotonic()
        while not stop.is_set():
            if time.monotonic() < next_at:
                stop.wait(min(1.0, next_at - time.monotonic()))
                continue
            update = self.weights.take()
            if update is None:  # nothing newer than what was evaluated: look again soon
                stop.wait(1.0)
                continue
            version, tensors = update
            self.policy.load(version, tensors)
            try:
                rec = self.evaluate_now(version, self.env_steps())
            except Stopped:
                log.info("evaluator: stopped in the middle of an evaluation of version %d (not recorded)", version)
                break
            self.record(rec, tensors)
            # every_s after this one ended, and long enough that evaluation stays within max_cpu_share of a core
            pause = max(self.every_s, self._last_cpu_s / self.config.evaluator.max_cpu_share - rec["eval_s"])
            next_at = time.monotonic() + pause
        self.shell.maybe_publish_stats(self.stats, force=True)
        if self._tb is not None:
            self._tb.close()


def run(config: RunConfig, connect: list[str], service_id: str = "0", resume: bool = False) -> None:
    """Run the evaluator until stopped."""
    lower_own_priority(config.evaluator.nice, "evaluator")  # threads and session group, as the actors
    torch.set_num_threads(config.evaluator.torch_threads)
    with ServiceShell("evaluator", service_id, config, connect) as shell:
        EvaluatorServer(shell, config, resume).serve()
