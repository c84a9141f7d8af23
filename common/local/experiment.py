"""`mac experiment`: every body x seed through teacher (TD3 on privileged state) -> student (DAgger,
the paper's vision actor), held-out evaluation, aggregation, plots, a report. Resumable.

Layout of `out` (results/NAME)::

    runs/<body>-s<seed>/teacher/   teacher.pt, evals.json, curve.json      (TeacherTrainer)
    runs/<body>-s<seed>/student/   student.pt, distill.json                 (Distiller)
    runs/<body>-s<seed>/done.json  the run's final figures; present = never redone
    runs/<body>-s<seed>/progress.json  where a run in flight is (phase, steps, latest held-out success);
                                   `mac status --experiment results/NAME` reads these (experiment_status)
    summary.json, report.md, *.png, squeeze.gif, <body>.pt (best seed's student)

A run without done.json is redone (from its teacher when teacher/done.json shows that one finished),
so an interrupted experiment restarts cleanly; finished runs are kept. Delete a run's done.json and
student/ to redo only its student. Evaluation uses scenes from `eval_seed`, which no training uses.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.agent.evaluate import evaluate, fly, wilson_interval, write_video
from common.config import RunConfig, to_toml
from common.local.distill import Distiller
from common.local.teacher import TeacherTrainer
from common.nets.policy_file import load_policy
from common.persist import atomic_write
from common.runtime.runlock import pid_alive

log = logging.getLogger(__name__)
BODIES = ("squeezable", "fixed", "fixed-h")


@dataclasses.dataclass(frozen=True)
class ExperimentPlan:
    name: str
    preset: str
    bodies: tuple[str, ...]
    seeds: int
    teacher_steps: int
    distill_rounds: int
    distill_steps: int
    eval_episodes: int
    eval_seed: int
    eval_max_steps: int = 1000  # time limit of a held-out episode (the paper's episode length)
    proprio: bool = True  # the student also sees velocity, roll/pitch and its previous action

    def run_names(self) -> list[tuple[str, int]]:
        return [(b, s) for b in self.bodies for s in range(self.seeds)]


class ProgressFile:
    """`progress.json` of one run in flight, rewritten at most every `every_s` seconds (and at each phase
    change) with `atomic_write`, so a reader never sees half of it (no fsync: it is for watching only)."""

    def __init__(self, folder: Path, every_s: float = 5.0):
        self.path, self.every_s = folder / "progress.json", every_s
        self.state: dict = {"pid": os.getpid(), "started": time.time()}
        self._last = 0.0

    def update(self, force: bool = False, **fields) -> None:
        if fields.get("phase") not in (None, self.state.get("phase")):
            force = True
        self.state.update(fields)
        now = time.monotonic()
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        self.state["time"] = time.time()
        text = json.dumps(self.state)
        try:
            atomic_write(self.path, lambda tmp: tmp.write_text(text), keep_previous=False, fsync=False)
        except OSError as exc:  # progress is for watching only: never worth the run
            log.warning("could not write %s: %s", self.path, exc)


def run_one(cfg: RunConfig, plan: ExperimentPlan, body: str, seed: int, folder: Path,
            progress: Callable[[str], None] = lambda _m: None) -> dict:
    """Teacher, then student, for one body and seed; writes folder/done.json and returns it."""
    t0 = time.monotonic()
    watch = ProgressFile(folder)

    def on_teacher(done: int, st: dict, trainer) -> None:
        evals = trainer.evals
        watch.update(phase="teacher", steps=done, of=plan.teacher_steps, train_success=st["train_success"],
                     heldout_success=evals[-1]["eval"]["success_rate"] if evals else None,
                     heldout_at=evals[-1]["steps"] if evals else None)
        progress(f"{body} s{seed} teacher {done:,}/{plan.teacher_steps:,} train success {st['train_success']:.2f}")

    def on_round(r: int, rec: dict) -> None:
        watch.update(phase="student", steps=r, of=plan.distill_rounds, heldout_success=rec["eval"]["success_rate"],
                     heldout_at=f"round {r}", force=True)
        progress(f"{body} s{seed} student round {r}/{plan.distill_rounds} success {rec['eval']['success_rate']:.2f}")

    env = dataclasses.replace(cfg.env, morphology=body)
    teacher_cfg = dataclasses.replace(cfg.teacher, steps=plan.teacher_steps, eval_episodes=plan.eval_episodes,
                                      eval_seed=plan.eval_seed)
    teacher_done = folder / "teacher" / "done.json"
    if teacher_done.exists():  # a finished teacher is kept when only the student is redone
        tdone = json.loads(teacher_done.read_text())
    else:
        trainer = TeacherTrainer(env, teacher_cfg, seed=seed, out=folder / "teacher")
        trainer.train(lambda done, st: on_teacher(done, st, trainer))
        tdone = {"steps": trainer.steps, "wall_s": time.monotonic() - t0,
                 "evals": [{"steps": e["steps"], **e["eval"]} for e in trainer.evals]}
        teacher_done.write_text(json.dumps(tdone, indent=1))
    t1 = time.monotonic()
    teacher = load_policy(folder / "teacher" / "teacher.pt")
    d = Distiller(teacher, {"morphology": body, "max_episode_steps": env.max_episode_steps}, seed=seed,
                  out=folder / "student", eval_episodes=plan.eval_episodes, eval_seed=plan.eval_seed,
                  vae_path=cfg.actor.vae_path or None, proprio=plan.proprio)
    watch.update(phase="student", steps=0, of=plan.distill_rounds, heldout_success=None, heldout_at=None)
    d.run(plan.distill_rounds, plan.distill_steps, on_round)
    watch.update(phase="final evaluation", steps=0, of=0)
    # the final figures at the evaluation time limit of the paper's episodes (1 000 steps)
    student_eval = evaluate_policy(folder / "student" / "student.pt", body, plan)
    teacher_eval = evaluate_policy(folder / "teacher" / "teacher.pt", body, plan)
    done = {
        "body": body, "seed": seed, "preset": plan.preset,
        "teacher_steps": tdone["steps"], "student_env_steps": d.env_steps,
        "teacher_wall_s": tdone["wall_s"], "student_wall_s": time.monotonic() - t1,
        "wall_s": tdone["wall_s"] + time.monotonic() - t1,
        "teacher": teacher_eval, "student": student_eval,
        "teacher_evals": tdone["evals"],
        "student_rounds": [{"round": h["round"], "env_steps": h["env_steps"], **h["eval"]} for h in d.history],
    }
    (folder / "done.json").write_text(json.dumps(done, indent=1))
    watch.path.unlink(missing_ok=True)
    return done


def experiment_status(out: Path) -> list[dict]:
    """Every run of the experiment in `out`: "done" (its held-out figures), "running" (its progress file),
    "interrupted" (a progress file whose writer is gone) or "waiting". Reads files only."""
    plan_file = out / "plan.json"
    if not plan_file.exists():
        raise FileNotFoundError(f"{out} holds no experiment (no plan.json); start one with mac experiment")
    plan = json.loads(plan_file.read_text())
    rows = []
    for body in plan["bodies"]:
        for seed in range(plan["seeds"]):
            folder = out / "runs" / f"{body}-s{seed}"
            row: dict = {"body": body, "seed": seed}
            if (folder / "done.json").exists():
                done = json.loads((folder / "done.json").read_text())
                row.update(state="done", teacher_success=done["teacher"]["success_rate"],
                           student_success=done["student"]["success_rate"], wall_min=done["wall_s"] / 60)
            elif (folder / "progress.json").exists():
                try:
                    prog = json.loads((folder / "progress.json").read_text())
                except (OSError, json.JSONDecodeError):
                    prog = {}
                row.update(state="running" if pid_alive(prog.get("pid")) else "interrupted", **prog)
                row["age_s"] = time.time() - prog.get("time", time.time())
            else:
                row["state"] = "waiting"
            rows.append(row)
    return rows


def evaluate_policy(path: Path, body: str, plan: ExperimentPlan, keep_trace: bool = False):
    import gymnasium as gym

    pol = load_policy(path)

    def make():
        return gym.make("mac/SqueezeDrone-v0", morphology=body, obs_mode=pol.obs_mode,
                        proprio=bool(pol.env.get("proprio", False)),
                        max_episode_steps=plan.eval_max_steps)
    result = evaluate(pol.act, make, plan.eval_episodes, plan.eval_seed, n_envs=8, keep_trace=keep_trace)
    return result if keep_trace else result.summary()


def _run_in_worker(cfg: RunConfig, plan: ExperimentPlan, body: str, seed: int, folder: Path) -> dict:
    import torch

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run_one(cfg, plan, body, seed, folder)


def run_experiment(cfg: RunConfig, plan: ExperimentPlan, out: Path, progress: Callable[[str], None],
                   jobs: int = 1) -> dict:
    """Every body x seed not done yet; `jobs` > 1 trains that many runs at once, one process each."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(to_toml(cfg))
    (out / "plan.json").write_text(json.dumps(dataclasses.asdict(plan), indent=1))
    t0 = time.monotonic()
    results: dict[tuple[str, int], dict] = {}
    todo = []
    for body, seed in plan.run_names():
        folder = out / "runs" / f"{body}-s{seed}"
        done_file = folder / "done.json"
        if done_file.exists():
            log.info("%s s%d: done before, kept", body, seed)
            results[(body, seed)] = json.loads(done_file.read_text())
            continue
        if folder.exists():
            keep_teacher = (folder / "teacher" / "done.json").exists()
            log.info("%s s%d: unfinished, redone%s", body, seed, " from its finished teacher" if keep_teacher else "")
            for child in folder.iterdir():
                if not (keep_teacher and child.name == "teacher"):
                    shutil.rmtree(child) if child.is_dir() else child.unlink()
        todo.append((body, seed, folder))

    def ordered() -> list[dict]:
        return [results[k] for k in plan.run_names() if k in results]

    if jobs <= 1:
        for body, seed, folder in todo:
            results[(body, seed)] = run_one(cfg, plan, body, seed, folder, progress)
            write_outputs(cfg, plan, out, ordered(), time.monotonic() - t0)
    elif todo:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(_run_in_worker, cfg, plan, b, s, f): (b, s) for b, s, f in todo}
            progress(f"{len(todo)} runs, {jobs} at a time")
            for fut in as_completed(futures):
                body, seed = futures[fut]
                results[(body, seed)] = fut.result()
                progress(f"{body} s{seed} done ({len(results)}/{len(plan.run_names())})")
                write_outputs(cfg, plan, out, ordered(), time.monotonic() - t0)
    return write_outputs(cfg, plan, out, ordered(), time.monotonic() - t0)


def aggregate(runs: list[dict], who: str) -> dict:
    """Per body: success (pooled episodes and over seeds), gap passes, collisions by kind, return."""
    out = {}
    for body in sorted({r["body"] for r in runs}):
        rs = [r[who] for r in runs if r["body"] == body]
        n = sum(r["episodes"] for r in rs)
        k = sum(round(r["success_rate"] * r["episodes"]) for r in rs)
        per_seed = [r["success_rate"] for r in rs]
        kinds: dict[str, int] = {}
        for r in rs:
            for kind, v in r["collisions_by_kind"].items():
                kinds[kind] = kinds.get(kind, 0) + v
        out[body] = {
            "seeds": len(rs), "episodes": n, "success_rate": k / n if n else 0.0,
            "success_ci95": list(wilson_interval(k, n)),
            "success_per_seed": per_seed, "success_std_over_seeds": float(np.std(per_seed)) if rs else 0.0,
            "gap_pass_rate": float(np.mean([r["gap_pass_rate"] for r in rs])),
            "collision_rate": float(np.mean([r["collision_rate"] for r in rs])),
            "timeout_rate": float(np.mean([r["timeout_rate"] for r in rs])),
            "collisions_by_kind": kinds,
            "mean_return": float(np.mean([r["mean_return"] for r in rs])),
        }
    return out


def write_outputs(cfg: RunConfig, plan: ExperimentPlan, out: Path, runs: list[dict], wall_s: float) -> dict:
    summary = {
        "plan": dataclasses.asdict(plan), "wall_s_this_part": wall_s,
        "settings": json.loads(json.dumps(dataclasses.asdict(cfg))),
        "runs": [{k: v for k, v in r.items() if k not in ("teacher_evals", "student_rounds")} for r in runs],
        "teacher": aggregate(runs, "teacher"), "student": aggregate(runs, "student"),
    }
    best = {}
    for body in {r["body"] for r in runs}:
        cands = [r for r in runs if r["body"] == body]
        b = max(cands, key=lambda r: (r["student"]["success_rate"], r["student"]["mean_return"]))
        src = out / "runs" / f"{body}-s{b['seed']}" / "student" / "student.pt"
        shutil.copyfile(src, out / f"{body}.pt")
        best[body] = b["seed"]
    summary["best_seed"] = best
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    plots = make_plots(out, plan, runs)
    if "squeezable" in best:
        try:
            make_gif(out / "squeezable.pt", "squeezable", plan, out / "squeeze.gif")
        except Exception as exc:  # noqa: BLE001 - a missing GIF must not lose the experiment's figures
            log.warning("no GIF: %s", exc)
    write_report(out, plan, summary, plots)
    return summary


def make_plots(out: Path, plan: ExperimentPlan, runs: list[dict]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    colors = {"squeezable": "tab:blue", "fixed": "tab:red", "fixed-h": "tab:green"}
    bodies = sorted({r["body"] for r in runs}, key=BODIES.index)

    def curves(body):
        out_ = []
        for r in runs:
            if r["body"] != body:
                continue
            f = out / "runs" / f"{body}-s{r['seed']}" / "teacher" / "curve.json"
            if f.exists():
                out_.append(json.loads(f.read_text()))
        return out_

    # Fig. 4b counterpart: training-episode return, mean +- std over seeds
    for key, fname, ylabel in (("train_return", "return.png", "episode return (training, last 100)"),
                               ("train_success", "train_success.png", "success rate (training, last 100)")):
        fig, ax = plt.subplots(figsize=(6.4, 3.8))
        for body in bodies:
            cs = [c for c in curves(body) if c]
            if not cs:
                continue
            n = min(len(c) for c in cs)
            x = np.array([p["steps"] for p in cs[0][:n]])
            y = np.array([[p[key] for p in c[:n]] for c in cs])
            m, s = y.mean(0), y.std(0)
            ax.plot(x, m, color=colors[body], label=f"{body} ({len(cs)} seeds)")
            ax.fill_between(x, m - s, m + s, color=colors[body], alpha=0.2)
        ax.set_xlabel("teacher env steps")
        ax.set_ylabel(ylabel)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
        fig.tight_layout()
        fig.savefig(out / fname, dpi=100)
        plt.close(fig)
        names.append(fname)
    # held-out success at each evaluation point (teacher) and after each DAgger round (student)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
    for body in bodies:
        for r in runs:
            if r["body"] != body:
                continue
            a1.plot([e["steps"] for e in r["teacher_evals"]], [e["success_rate"] for e in r["teacher_evals"]],
                    marker="o", color=colors[body], alpha=0.7, label=body if r["seed"] == 0 else None)
            a2.plot([e["round"] for e in r["student_rounds"]], [e["success_rate"] for e in r["student_rounds"]],
                    marker="o", color=colors[body], alpha=0.7, label=body if r["seed"] == 0 else None)
    a1.set_title("teacher: held-out success")
    a1.set_xlabel("env steps")
    a2.set_title("student: held-out success")
    a2.set_xlabel("DAgger round")
    for a in (a1, a2):
        a.set_ylim(-0.02, 1.02)
        if a.get_legend_handles_labels()[0]:
            a.legend()
    fig.tight_layout()
    fig.savefig(out / "heldout_success.png", dpi=100)
    plt.close(fig)
    names.append("heldout_success.png")
    # where does the squeezable policy squeeze?
    if (out / "squeezable.pt").exists():
        res = evaluate_policy(out / "squeezable.pt", "squeezable",
                              dataclasses.replace(plan, eval_episodes=min(plan.eval_episodes, 10)), keep_trace=True)
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        for e in res.episodes:
            d, xi = zip(*e.trace, strict=True) if e.trace else ((), ())
            ax.plot(d, xi, alpha=0.6, color="tab:green" if e.outcome == "success" else "tab:gray")
        ax.axvline(0.0, color="k", lw=0.8)
        ax.invert_xaxis()
        ax.set_xlabel("distance to the wall plane (m); green: success")
        ax.set_ylabel("xi (0 = X, 1 = H)")
        ax.set_title("squeezable student: squeeze against distance to the wall")
        fig.tight_layout()
        fig.savefig(out / "xi_vs_distance.png", dpi=100)
        plt.close(fig)
        names.append("xi_vs_distance.png")
    return names


def make_gif(policy_path: Path, body: str, plan: ExperimentPlan, path: Path) -> None:
    import gymnasium as gym

    pol = load_policy(policy_path)
    max_steps = min(plan.eval_max_steps, 400)
    env = gym.make("mac/SqueezeDrone-v0", morphology=body, obs_mode=pol.obs_mode, render_mode="rgb_array",
                   proprio=bool(pol.env.get("proprio", False)),
                   max_episode_steps=max_steps)
    best = None
    for k in range(min(plan.eval_episodes, 5)):  # the first held-out scene it passes, else the first one
        flight = fly(env, lambda obs: pol.act([obs])[0], plan.eval_seed + k, frame_every=3, max_steps=max_steps,
                     options={"start": "normal"})
        if best is None or flight.info["gap_passed"]:
            best = flight
        if flight.info["gap_passed"]:
            break
    env.close()
    write_video(path, best.frames, fps=1 / 0.15, shrink=3)


def write_report(out: Path, plan: ExperimentPlan, summary: dict, plots: list[str]) -> None:
    lines = [f"# Experiment `{plan.name}`", "",
             f"Preset `{plan.preset}`; bodies {', '.join(plan.bodies)}; {plan.seeds} seed(s) each; teacher "
             f"{plan.teacher_steps:,} env steps, student {plan.distill_rounds} DAgger rounds x "
             f"{plan.distill_steps:,} env steps; held-out evaluation: {plan.eval_episodes} scenes from seed "
             f"{plan.eval_seed} (never used in training), normal start, 0.50 m gap, {plan.eval_max_steps}-step limit, "
             "deterministic actor.", "",
             "## Per run", "",
             "| body | seed | teacher steps | teacher success | student success | student gap passes | "
             "collisions (student) | wall time |", "|---|---|---|---|---|---|---|---|"]
    for r in summary["runs"]:
        kinds = ", ".join(f"{k} {v}" for k, v in r["student"]["collisions_by_kind"].items() if v) or "none"
        lines.append(f"| {r['body']} | {r['seed']} | {r['teacher_steps']:,} | {r['teacher']['success_rate']:.2f} | "
                     f"{r['student']['success_rate']:.2f} | {r['student']['gap_pass_rate']:.2f} | {kinds} | "
                     f"{r['wall_s'] / 60:.1f} min |")
    lines += ["", "## Aggregated (success pooled over seeds, 95 % Wilson interval)", "",
              "| body | who | success | 95 % interval | gap passes | collisions | mean return |",
              "|---|---|---|---|---|---|---|"]
    for who in ("teacher", "student"):
        for body, a in summary[who].items():
            lo, hi = a["success_ci95"]
            lines.append(f"| {body} | {who} | {a['success_rate']:.2f} | {lo:.2f}-{hi:.2f} | {a['gap_pass_rate']:.2f} | "
                         f"{a['collision_rate']:.2f} | {a['mean_return']:.1f} |")
    lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    if (out / "squeeze.gif").exists():
        lines += ["", "![the squeezable student on a held-out scene](squeeze.gif)"]
    lines += ["", "## How it was produced", "",
              f"`mac experiment {plan.name} --preset {plan.preset} --seeds {plan.seeds} --bodies "
              f"{','.join(plan.bodies)} --teacher-steps {plan.teacher_steps}` (settings in `config.toml` and "
              "`summary.json`). Each run: a TD3 teacher on the env's privileged state (no rendering), then DAgger "
              "into the paper's vision actor ([VAE latent, xi] -> action), both evaluated on the same held-out "
              "scenes.", "",
              "## Deviations from the paper", "",
              "- MuJoCo instead of Isaac Sim; a 64 x 112 depth image instead of 480 x 848 (the VAE is ours).",
              "- The student is trained by imitation of a privileged RL teacher (DAgger), not by DDPG on depth; "
              "the teacher learns when to squeeze by itself (no scripted pilot is used for training).",
              "- Task rules of the preset (see `config.toml`): time cost, gap bonus, funnel shaping, heading cost, "
              "start curriculum, 400-step training episodes; the `paper` preset keeps the paper's rules.",
              "- Training ran through one process per run, not the distributed actor/replay/learner service."]
    (out / "report.md").write_text("\n".join(lines) + "\n")
