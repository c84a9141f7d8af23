"""The experiment's outputs from its finished runs: aggregated statistics, plots, the GIF, report.md and
summary.json, plus each body's best-seed student as <body>.pt."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from common.agent.evaluate import fly, wilson_interval, write_video
from common.config import RunConfig
from common.local.experiment.heldout import evaluate_policy, heldout_env
from common.local.experiment.plan import ExperimentPlan, run_folder
from common.nets.policy_file import load_policy
from common.sim.registration import MORPHOLOGIES

log = logging.getLogger(__name__)
COLORS = dict(zip(MORPHOLOGIES, ("tab:blue", "tab:red", "tab:green"), strict=True))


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
        shutil.copyfile(run_folder(out, body, b["seed"]) / "student" / "student.pt", out / f"{body}.pt")
        best[body] = b["seed"]
    summary["best_seed"] = best
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    plots = make_plots(cfg, out, plan, runs)
    if "squeezable" in best:
        try:
            make_gif(cfg, out / "squeezable.pt", "squeezable", plan, out / "squeeze.gif")
        except Exception as exc:  # noqa: BLE001 - a missing GIF must not lose the experiment's figures
            log.warning("no GIF: %s", exc)
    write_report(cfg, out, plan, summary, plots)
    return summary


def make_plots(cfg: RunConfig, out: Path, plan: ExperimentPlan, runs: list[dict]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    bodies = sorted({r["body"] for r in runs}, key=MORPHOLOGIES.index)

    def curves(body):
        out_ = []
        for r in runs:
            if r["body"] != body:
                continue
            f = run_folder(out, body, r["seed"]) / "teacher" / "curve.json"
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
            ax.plot(x, m, color=COLORS[body], label=f"{body} ({len(cs)} seeds)")
            ax.fill_between(x, m - s, m + s, color=COLORS[body], alpha=0.2)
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
                    marker="o", color=COLORS[body], alpha=0.7, label=body if r["seed"] == 0 else None)
            a2.plot([e["round"] for e in r["student_rounds"]], [e["success_rate"] for e in r["student_rounds"]],
                    marker="o", color=COLORS[body], alpha=0.7, label=body if r["seed"] == 0 else None)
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
        res = evaluate_policy(cfg, out / "squeezable.pt", "squeezable",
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


def make_gif(cfg: RunConfig, policy_path: Path, body: str, plan: ExperimentPlan, path: Path) -> None:
    pol = load_policy(policy_path)
    max_steps = min(plan.eval_max_steps, 400)
    env = heldout_env(cfg, pol, body, max_steps, render_mode="rgb_array")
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


def write_report(cfg: RunConfig, out: Path, plan: ExperimentPlan, summary: dict, plots: list[str]) -> None:
    lo, hi = cfg.env.gap_width
    gap = f"{lo:.2f} m gap" if lo == hi else f"{lo:.2f}-{hi:.2f} m gap"
    lines = [f"# Experiment `{plan.name}`", "",
             f"Preset `{plan.preset}`; bodies {', '.join(plan.bodies)}; {plan.seeds} seed(s) each; teacher "
             f"{plan.teacher_steps:,} env steps, student {plan.distill_rounds} DAgger rounds x "
             f"{plan.distill_steps:,} env steps; held-out evaluation: {plan.eval_episodes} scenes from seed "
             f"{plan.eval_seed} (never used in training), normal start, {gap}, {plan.eval_max_steps}-step limit, "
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
