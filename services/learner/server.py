"""Learner service: DDPG fed by the replay service, weights broadcast to actors, atomic checkpoints.

The sampler keeps `prefetch` sample queries in flight, so the bus round trip overlaps the update.
Weights go out on `weights` every `publish_every` updates with version = number of updates so far
(monotonic, restored on resume); a queryable on the same key answers late-joining actors with the
latest weights. Policy lag = current version - the version that produced each sampled transition
(demonstrations, flown by the scripted pilot with no weights, left out).
"""

from __future__ import annotations

import itertools
import logging
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np
import torch
import zenoh

from common.agent.evaluate import better
from common.agent.learner import DDPG
from common.agent.spec import OBS_DIM
from common.agent.types import ACT_DIM, DEMO_VERSION
from common.config import RunConfig
from common.persist import (
    EXIT_CONFIG,
    ConfigMismatchError,
    Persister,
    clean_temp,
    fsync_dir,
    load_generations,
    previous,
)
from common.service import RateMeter, ServiceShell, TokenBuckets
from common.stats import StatsBoard, number
from common.wire import protocol

log = logging.getLogger(__name__)

_DONE = object()


def _cpu_copy(obj):
    """A deep copy of a state dict with every tensor cloned to the CPU (safe to save in a thread)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().to("cpu", copy=True)
    if isinstance(obj, dict):
        return {k: _cpu_copy(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_cpu_copy(v) for v in obj)
    return obj


class VersionFile:
    """The highest weights version ever published, rewritten in place and fsync'ed before each publish
    (a power cut right after a publish must not bring a lower version back); the file's folder is fsync'ed
    when the file is created. One fsync of 24 bytes per publish (every `publish_every` updates)."""

    WIDTH = 24

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        created = not path.exists()
        self._fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        if created:
            fsync_dir(path.parent)
        raw = os.pread(self._fd, self.WIDTH, 0)
        try:
            self.highest = int(raw.decode().strip() or 0)
        except ValueError:
            log.error("%s holds %r, not a version; counting from 0", path, raw[:40])
            self.highest = 0

    def record(self, version: int) -> bool:
        """Keep `version` if it is the highest yet; False when the disk refused (the caller counts it)."""
        if version <= self.highest:
            return True
        self.highest = version
        try:
            os.pwrite(self._fd, str(version).ljust(self.WIDTH).encode(), 0)
            os.fsync(self._fd)
        except OSError as exc:
            log.error("could not record weights version %d: %s", version, exc)
            return False
        return True

    def close(self) -> None:
        try:
            os.fsync(self._fd)
        except OSError:
            pass
        os.close(self._fd)


class PrefetchSampler:
    """Keeps `depth` sample queries in flight; decoded replies land in a queue for the update loop."""

    def __init__(self, shell: ServiceShell, batch_size: int, depth: int, batches_per_query: int = 1,
                 timeout_s: float = 2.0, obs_dim: int = OBS_DIM, state_dim: int = 0):
        self.shell = shell
        self.obs_dim = obs_dim
        self.state_dim = state_dim
        self.batch_size = batch_size
        self.depth = depth
        # One query may carry k uniform batches (k * batch_size rows drawn with replacement, split
        # in k): the same distribution as k queries, at a k-th of the round trips.
        self.batches_per_query = batches_per_query
        self.timeout_s = timeout_s
        self.ready: queue.Queue = queue.Queue()
        self._pending: list[protocol.TransitionBatch] = []
        self.in_flight = 0
        self.not_ready = 0
        self._ids = itertools.count()
        self._querier = shell.session.declare_querier(shell.keys.replay_sample, timeout=timeout_s)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            self.shell.reject("sample reply", RuntimeError(reply.err.payload.to_bytes()[:200]))
            return
        try:
            msg = protocol.decode_sample_reply(reply.ok.payload.to_bytes(), self.obs_dim, ACT_DIM,
                                               state_dim=self.state_dim)
        except protocol.ProtocolError as exc:
            self.shell.reject("sample reply", exc)
            return
        self.ready.put(msg)

    def fill(self) -> None:
        while self.in_flight < self.depth:
            payload = protocol.encode_sample_request(self.batch_size * self.batches_per_query, next(self._ids))
            self.in_flight += 1
            # indirect=False: run on Zenoh's thread (decode + put, never blocking) instead of a new
            # Python thread per query.
            handler = zenoh.handlers.Callback(self._on_reply, lambda: self.ready.put(_DONE), indirect=False)
            self._querier.get(handler=handler, payload=payload)

    def next_batch(self, stop: threading.Event, idle=lambda: None) -> protocol.TransitionBatch | None:
        """The next sampled batch, or None when stopping. While the replay is not ready it backs off
        briefly and calls `idle()` (the server publishes its stats from there)."""
        if self._pending:
            return self._pending.pop()
        while not stop.is_set():
            self.fill()
            try:
                item = self.ready.get(timeout=0.1)
            except queue.Empty:
                idle()
                continue
            if item is _DONE:
                self.in_flight -= 1
            elif item.batch is None:
                self.not_ready += 1
                idle()
                stop.wait(0.02)  # the replay asked us to wait for data
            else:
                b, k = item.batch, self.batches_per_query
                n = self.batch_size
                self._pending = [b.select(slice(i * n, (i + 1) * n)) for i in range(1, min(k, len(b) // n))]
                return b.select(slice(0, n))
        return None

    def close(self) -> None:
        self._querier.undeclare()


class LearnerServer:
    def __init__(self, shell: ServiceShell, ddpg: DDPG, sampler: PrefetchSampler, publish_every: int,
                 checkpoint_file: Path, checkpoint_interval_s: float, log_every: int, tb_dir: Path | None,
                 resume: bool, policy_file: Path | None = None, weights_queries_per_s: float = 0.0,
                 weights_query_burst: float = 10.0, best_file: Path | None = None, weights_dtype: str = "float32"):
        self.shell = shell
        self.weights_dtype = weights_dtype
        # `weights` queries: each answer is the full weights message (up to 64 MiB), so they are rate limited
        # per querier (token bucket; a querier is its source id when it sends one, Zenoh names it no other way,
        # so queries without one share a bucket). A refusal is a short error reply; the actor gets the weights
        # with the next publish anyway.
        self.weights_queries_per_s = weights_queries_per_s
        self.weights_query_burst = max(1.0, weights_query_burst)
        self.weights_queries_refused = 0
        self._query_tokens = TokenBuckets(weights_queries_per_s, self.weights_query_burst)
        self._query_lock = threading.Lock()
        self.policy_file = policy_file
        self.ddpg = ddpg
        self.sampler = sampler
        self.publish_every = publish_every
        self.checkpoint_file = checkpoint_file
        self.checkpoint_interval_s = checkpoint_interval_s
        self.log_every = log_every
        self.updates = RateMeter()
        self.version = 0
        self.metrics: dict[str, float] = {}
        self.lag = (0, 0.0, 0)
        self.wait_s = 0.0
        self.persist = Persister()
        self._ckpt_thread: threading.Thread | None = None
        self.last_checkpoint = time.time()
        self.version_offset = 0
        if resume:
            self._restore()
        else:  # a new run: an older run's checkpoint must not come back at the first restart
            for old in (checkpoint_file, previous(checkpoint_file)):
                old.unlink(missing_ok=True)
            clean_temp(checkpoint_file)  # (load_generations does it on resume)
        # Versions never go backwards, not even across a restart from an older checkpoint: the highest
        # version ever published is kept on disk, and the restarted learner continues above it.
        self._version_file = VersionFile(checkpoint_file.with_name("version"))
        self.version_offset = max(self.version_offset, self._version_file.highest + 1 - self.ddpg.updates, 0)
        self.updates.total = self.ddpg.updates
        self._latest_weights = b""
        keys = shell.keys
        s = shell.session
        self._pub = s.declare_publisher(keys.weights, congestion_control=zenoh.CongestionControl.DROP)
        self._weights_q = s.declare_queryable(keys.weights, self._on_weights_query)
        self._actor_stats = StatsBoard(s, shell.config.run, services="actor", on_reject=shell.reject)
        # best.pt: the weights of the best held-out evaluation (the evaluator sends each one with its weights)
        self.best_file = best_file
        self.best_version: int | None = None
        self.best_figures: dict | None = None  # the evaluation best.pt holds (common.agent.evaluate.better)
        self.best_writes = 0
        self._best_lock = threading.Lock()
        self._shapes = {k: tuple(v.shape) for k, v in ddpg.actor.state_dict().items()}
        if best_file is not None:
            if resume:
                self._read_best()
            else:
                best_file.unlink(missing_ok=True)
            self._eval_sub = s.declare_subscriber(keys.evaluation, self._on_evaluation)
        self._tb = None
        self._tb_dir = tb_dir
        self._tb_retry_at = 0.0
        self._open_tb()
        self.publish()

    def _restore(self) -> None:
        # weights_only: a planted checkpoint cannot run code on load. A corrupt or truncated file is
        # set aside and the previous generation used (CorruptFileError when none loads).
        loaded = load_generations(self.checkpoint_file, lambda p: torch.load(
            p, map_location=self.ddpg.device, weights_only=True), "learner checkpoint")
        if loaded is None:
            log.info("learner: no checkpoint at %s; starting from scratch", self.checkpoint_file)
            return
        state, used = loaded
        try:
            self.ddpg.load_state_dict(state["ddpg"])
        except (ValueError, KeyError, RuntimeError) as exc:  # another obs_dim / hidden / algo than the config's
            raise ConfigMismatchError(
                f"the learner checkpoint {used} does not fit the run's config ({exc}); refusing to start. Restore "
                f"the config ([agent] hidden, algo, [env] obs_mode/proprio), or move {used.name} away / start "
                f"without --resume to begin afresh") from exc
        self.version = int(state["version"])
        self.version_offset = int(state.get("version_offset", 0))
        log.info("learner resumed from %s: %d updates, version %d", used, self.ddpg.updates, self.version)

    def checkpoint(self, background: bool = False) -> None:
        """Copy the state here (fast), write it in a thread of its own (fsync'ed, two generations)."""
        if self._ckpt_thread is not None and self._ckpt_thread.is_alive():
            if background:
                return
            self._ckpt_thread.join()
        state = {"ddpg": _cpu_copy(self.ddpg.state_dict()), "version": self.version,
                 "version_offset": self.version_offset, "time": time.time()}
        updates = self.ddpg.updates

        def write() -> None:
            if self.persist.write(self.checkpoint_file, lambda tmp: torch.save(state, tmp), "learner checkpoint"):
                self.last_checkpoint = state["time"]
                log.info("learner checkpoint: %d updates to %s", updates, self.checkpoint_file)
            if self.policy_file is not None:
                self._write_policy(state)

        if background:
            self._ckpt_thread = threading.Thread(target=write, name="learner-checkpoint", daemon=True)
            self._ckpt_thread.start()
        else:
            write()

    def _write_policy(self, state: dict) -> None:
        """The actor of `state` as a policy file `mac eval --policy` reads (next to the checkpoint)."""
        from common.nets.policy import Actor
        from common.nets.policy_file import policy_meta, policy_settings, save_policy

        d = self.ddpg
        actor = Actor(d.obs_dim, d.act_dim, tuple(d.config.hidden))
        actor.load_state_dict(state["ddpg"]["actor"])
        env, cfg = self.shell.config.env, self.shell.config
        meta = policy_meta("distributed", cfg.seed, None, run=cfg.run,
                           updates=state["ddpg"]["updates"], version=state["version"], vae_path=cfg.actor.vae_path)
        settings = policy_settings(env)
        self.persist.write(self.policy_file, lambda tmp: save_policy(tmp, actor, env.obs_mode, settings, meta),
                           "policy file")

    def _read_best(self) -> None:
        from common.nets.policy_file import PolicyFileError, load_policy

        if not self.best_file.exists():
            return
        try:
            meta = load_policy(self.best_file).meta
            self.best_version, self.best_figures = int(meta["version"]), dict(meta["eval"])
        except (PolicyFileError, KeyError, TypeError, ValueError) as exc:
            log.warning("learner: %s is unreadable (%s); the next evaluation replaces it", self.best_file, exc)

    def _on_evaluation(self, sample) -> None:
        try:
            ev = protocol.decode_evaluation(sample.payload.to_bytes(), self._shapes)
        except protocol.ProtocolError as exc:
            self.shell.reject("evaluation", exc)
            return
        with self._best_lock:  # Zenoh may call in from several threads
            if not better(ev.figures, self.best_figures):
                return  # only a better evaluation replaces best.pt
            if self._write_best(ev):
                self.best_version, self.best_figures = ev.version, dict(ev.figures)
                self.best_writes += 1
                log.info("learner: best.pt now version %d (held-out success %.2f over %d scenes from seed %d)",
                         ev.version, ev.figures["success_rate"], ev.episodes, ev.seed)

    def _write_best(self, ev: protocol.Evaluation) -> bool:
        """The evaluated actor as a policy file, replaced atomically (a reader sees the old or the new file)."""
        from common.nets.policy import Actor, load_actor_weights
        from common.nets.policy_file import policy_meta, policy_settings, save_policy

        d, cfg = self.ddpg, self.shell.config
        actor = Actor(d.obs_dim, d.act_dim, tuple(d.config.hidden))
        load_actor_weights(actor, ev.tensors)
        meta = policy_meta("distributed", cfg.seed, ev.env_steps, run=cfg.run, version=ev.version,
                           vae_path=cfg.actor.vae_path,
                           eval={"episodes": ev.episodes, "seed": ev.seed, **ev.figures})
        settings = policy_settings(cfg.env)
        return self.persist.write(self.best_file, lambda tmp: save_policy(tmp, actor, cfg.env.obs_mode, settings,
                                                                          meta), "best policy")

    def publish(self) -> None:
        version = self.ddpg.updates + self.version_offset
        if self._latest_weights and version == self.version:
            return  # these weights are on the bus already (the final publish right after a periodic one)
        self.version = version
        weights = self.ddpg.actor_weights()
        if not all(np.isfinite(w).all() for w in weights.values()):
            log.error("learner: actor weights are not finite at update %d; not published", self.ddpg.updates)
            return
        if not self._version_file.record(self.version):  # on disk before it is on the bus
            self.persist.errors += 1
        try:
            self._latest_weights = protocol.encode_weights(self.version, weights, self.weights_dtype)
        except ValueError as exc:  # float16 cannot hold these weights: this broadcast goes as float32
            log.warning("learner: %s", exc)
            self._latest_weights = protocol.encode_weights(self.version, weights)
        self._pub.put(self._latest_weights)

    def _querier(self, query) -> str:
        try:
            info = query.source_info
            return str(info.source_id.zid) if info is not None and info.source_id is not None else "anonymous"
        except Exception:  # an older Zenoh without source info on queries
            return "anonymous"

    def _allow_query(self, who: str) -> bool:
        if self.weights_queries_per_s <= 0:
            return True
        now = time.monotonic()
        with self._query_lock:
            ok = self._query_tokens.take(who, 1.0, now)
            if not ok:
                self.weights_queries_refused += 1
                k = self.weights_queries_refused
        if not ok and (k <= 5 or k % 1000 == 0):
            log.warning("learner: weights query from %s refused (over %g/s; %d refused)", who,
                        self.weights_queries_per_s, k)
        return ok

    def _on_weights_query(self, query) -> None:
        with query:
            if not self._allow_query(self._querier(query)):
                query.reply_err(b"rate limited: the weights come with the next publish")
                return
            if self._latest_weights:
                query.reply(query.key_expr, self._latest_weights)

    def stats(self) -> dict:
        out = {
            "updates": self.ddpg.updates,
            "updates_per_s": self.updates.tick(),
            "policy_version": self.version,
            "lag_min": self.lag[0],
            "lag_mean": self.lag[1],
            "lag_max": self.lag[2],
            "not_ready": self.sampler.not_ready,
            "wait_s": self.wait_s,
            "device": str(self.ddpg.device),
            "persist_errors": self.persist.errors,
            "skipped_updates": self.ddpg.skipped,
            "checkpoint_age_s": time.time() - self.last_checkpoint,
            "weights_queries_refused": self.weights_queries_refused,
            "best_success_rate": None if self.best_figures is None else self.best_figures["success_rate"],
            "best_version": self.best_version,
            "best_writes": self.best_writes,
        }
        out.update({k.replace("/", "_"): v for k, v in self.metrics.items()})
        return out

    def _open_tb(self) -> None:
        if self._tb_dir is None or time.monotonic() < self._tb_retry_at:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self._tb_dir))
        except OSError as exc:
            self._tb_failed(exc)

    def _tb_failed(self, exc: Exception) -> None:
        """TensorBoard files are not worth a crash: count the error, try again in a minute."""
        self.persist.errors += 1
        log.error("TensorBoard logging failed (%s); persist_errors=%d, retrying in 60 s", exc, self.persist.errors)
        if self._tb is not None:
            try:
                self._tb.close()
            except Exception:  # the writer thread already died of the same error
                pass
        self._tb = None
        self._tb_retry_at = time.monotonic() + 60.0

    def _log_tb(self) -> None:
        if self._tb is None:
            self._open_tb()
            if self._tb is None:
                return
        try:
            self._write_tb()
        except Exception as exc:  # OSError from the writer, re-raised by its queue
            self._tb_failed(exc)

    def _write_tb(self) -> None:
        step = self.ddpg.updates
        for k, v in self.metrics.items():
            self._tb.add_scalar(k if "/" in k else f"losses/{k}", v, step)
        self._tb.add_scalar("policy_lag/min", self.lag[0], step)
        self._tb.add_scalar("policy_lag/mean", self.lag[1], step)
        self._tb.add_scalar("policy_lag/max", self.lag[2], step)
        self._tb.add_scalar("charts/updates_per_s", self.updates.rate, step)
        actors = list(self._actor_stats.latest().values())
        for key in ("mean_return", "success_rate", "gap_pass_rate"):
            vals = [v for a in actors if (v := number(a, key, None)) is not None]
            if vals:
                self._tb.add_scalar(f"charts/{key}", float(np.mean(vals)), step)
        steps = sum(int(number(a, "env_steps")) for a in actors)
        self._tb.add_scalar("charts/env_steps", steps, step)

    def serve(self) -> None:
        last_ckpt = time.monotonic()
        stop = self.shell.stop
        while not stop.is_set():
            t0 = time.perf_counter()
            batch = self.sampler.next_batch(stop, idle=lambda: self.shell.maybe_publish_stats(self.stats))
            self.wait_s += time.perf_counter() - t0
            if batch is None:
                break
            metrics = self.ddpg.update(batch)
            if metrics.get("skipped"):
                if self.ddpg.skipped <= 5 or self.ddpg.skipped % 1000 == 0:
                    log.warning("learner: update skipped, loss %s is not finite (%d skipped)",
                                metrics.get("losses/critic"), self.ddpg.skipped)
                continue
            self.metrics = metrics
            self.updates.add(1)
            lag = self.version - batch.policy_version[batch.policy_version != DEMO_VERSION]
            if lag.size:
                self.lag = (int(lag.min()), float(lag.mean()), int(lag.max()))
            if self.ddpg.updates % self.publish_every == 0:
                self.publish()
            if self.ddpg.updates % self.log_every == 0:
                self._log_tb()
            self.shell.maybe_publish_stats(self.stats)
            if self.checkpoint_interval_s > 0 and time.monotonic() - last_ckpt > self.checkpoint_interval_s:
                self.checkpoint(background=True)
                last_ckpt = time.monotonic()
        self.publish()
        self.checkpoint()
        self._version_file.close()
        self.shell.maybe_publish_stats(self.stats, force=True)
        self.sampler.close()
        if self._tb is not None:
            try:
                self._tb.close()
            except Exception as exc:
                log.error("closing TensorBoard files failed: %s", exc)


def run(config: RunConfig, connect: list[str], service_id: str = "0", resume: bool = False) -> None:
    """Run the learner until stopped (SIGTERM/SIGINT or a shutdown on the bus)."""
    lc = config.learner
    torch.set_num_threads(lc.torch_threads)
    # Denormal floats (tiny Adam moments late in training) slow CPU math by ~10 %: flush them to 0.
    torch.set_flush_denormal(True)
    with ServiceShell("learner", service_id, config, connect) as shell:
        ddpg = DDPG(config.obs_dim, ACT_DIM, config.agent, device=lc.device, seed=config.seed,
                    state_dim=config.state_dim)
        sampler = PrefetchSampler(shell, config.agent.batch_size, lc.prefetch, lc.batches_per_query,
                                  obs_dim=config.obs_dim, state_dim=config.state_dim)
        try:
            server = LearnerServer(
                shell, ddpg, sampler, publish_every=lc.publish_every, checkpoint_file=config.paths.checkpoint,
                checkpoint_interval_s=lc.checkpoint_interval_s, log_every=lc.log_every,
                tb_dir=config.paths.tb("learner"), resume=resume, policy_file=config.paths.policy,
                weights_queries_per_s=lc.weights_queries_per_s,
                weights_query_burst=2.0 * lc.weights_queries_per_s + 2.0 * max(1, config.actors),
                best_file=config.paths.best, weights_dtype=lc.weights_dtype,
            )
        except ConfigMismatchError as exc:  # a restart would meet the same file: say so once and stop
            log.error("%s", exc)
            raise SystemExit(EXIT_CONFIG) from exc
        server.serve()
