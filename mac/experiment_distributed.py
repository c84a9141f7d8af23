"""`mac experiment --runner distributed`: every body x seed trained by the service itself (`mac up`), then its best
held-out policy (learner/best.pt, chosen by the run's evaluator on its own block) flown on the test block.

    results/<name>/runs/<body>-s<seed>/done.json   per run: env steps, wall time, the evaluator's curve, test figures
    results/<name>/<body>.pt                        the best seed's policy (meta.runner = "distributed"), its config
    results/<name>/summary.json, report.md, plots, squeeze.gif

The run folders themselves (replay snapshots, logs, checkpoints) stay under runs/<name>-<body>-s<seed>/ (not
results/): an interrupted run is resumed there by `mac up --resume`, a finished one is kept.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import shutil
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from common.agent.evaluate import best_of
from common.config import RunConfig, load_config, save_config
from common.local.experiment.heldout import evaluate_policy
from common.local.experiment.plan import ExperimentPlan, run_folder
from common.local.experiment.report import COLORS, aggregate, make_gif
from common.local.experiment.study import finished_runs
from common.sim.registration import MORPHOLOGIES

log = logging.getLogger("mac.experiment")
TARGET = 0.8  # the success the report times ("time to 80 %")
_STAMP = re.compile(r"^(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}),(\d{3}) ")


def run_name(plan: ExperimentPlan, body: str, seed: int) -> str:
    return f"{plan.name}-{body}-s{seed}"


SESSION_GAP_S = 120.0  # a running mac up logs its progress every 10 s: a longer silence is a stopped run


def sessions(*logs: Path) -> list[tuple[float, float]]:
    """(start, end) epoch seconds of each `mac up` session of a run, from the logs its supervisor wrote (detached:
    supervisor.log; in the foreground: its stderr, kept as <run>.experiment.log): a session begins at a line after
    more than SESSION_GAP_S of silence and ends at its last line (a stop and a resume within it count as one)."""
    stamps: list[float] = []
    for path in logs:
        if not path.exists():
            continue
        for line in path.read_text(errors="replace").splitlines():
            m = _STAMP.match(line)
            if m:
                t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").timestamp() + int(m.group(2)) / 1000
                stamps.append(t)
    out: list[list[float]] = []
    for t in sorted(stamps):
        if not out or t - out[-1][1] > SESSION_GAP_S:
            out.append([t, t])
        out[-1][1] = t
    return [(a, b) for a, b in out]


_STEPS = re.compile(r" steps ([\d,]+)(?:/[\d,]+)?  ")


def last_env_steps(*logs: Path) -> int:
    """The env steps of the last progress line `mac up` wrote (what the replay stored), 0 when none."""
    steps = 0
    for path in logs:
        if path.exists():
            for m in _STEPS.finditer(path.read_text(errors="replace")):
                steps = int(m.group(1).replace(",", ""))
    return steps


def train_wall_s(spans: list[tuple[float, float]], at: float | None = None) -> float:
    """Training wall time summed over sessions, up to epoch time `at` (None: all)."""
    total = 0.0
    for a, b in spans:
        if at is not None and at < a:
            break
        total += (min(b, at) if at is not None else b) - a
    return total


def first_reaching(evals: list[dict], key: str, target: float = TARGET):
    """`key` of the first evaluation at or above `target` success (None: never)."""
    return next((e[key] for e in evals if e["success_rate"] >= target), None)


def train_run(cfg_file: Path | None, plan: ExperimentPlan, body: str, seed: int, steps: int, actors: int,
              run_dir: Path, progress) -> Path:
    """Train (or resume) one run through `mac up`; returns its folder."""
    name = run_name(plan, body, seed)
    folder = run_dir / name
    cmd = [sys.executable, "-m", "mac.cli", "up", "--run", name, "--run-dir", str(run_dir), "--max-steps", str(steps)]
    if (folder / "config.toml").exists():
        cmd += ["--resume"]
    else:
        cmd += ["--preset", plan.preset, "--morphology", body, "--seed", str(seed), "--actors", str(actors)]
        if cfg_file is not None:
            cmd += ["--config", str(cfg_file)]
    progress(f"{body} s{seed}: mac up ({'resumed' if '--resume' in cmd else 'new'}, {steps:,} env steps)")
    log.info("%s", " ".join(cmd))
    with open(_mkdir(run_dir) / f"{name}.experiment.log", "a") as out:
        rc = subprocess.call(cmd, stdout=out, stderr=subprocess.STDOUT)
    if rc != 0:
        raise RuntimeError(f"mac up for {name} failed (exit {rc}); see {run_dir / (name + '.experiment.log')} and "
                           f"{folder / 'logs'}")
    return folder


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def finish_run(plan: ExperimentPlan, body: str, seed: int, folder: Path, out: Path) -> dict:
    """Fly the run's best policy on the test block and write done.json (with the curve and the run's config)."""
    cfg = load_config(folder / "config.toml")
    paths = cfg.paths
    policy = paths.best if paths.best.exists() else paths.policy
    evals = [json.loads(line) for line in paths.evals.read_text().splitlines() if line.strip()] \
        if paths.evals.exists() else []
    logs = (paths.supervisor_log, folder.parent / f"{folder.name}.experiment.log")
    spans = sessions(*logs)
    for e in evals:
        e["train_wall_s"] = train_wall_s(spans, e["time"])
    dest = _mkdir(run_folder(out, body, seed))
    shutil.copyfile(policy, dest / "policy.pt")
    shutil.copyfile(folder / "config.toml", dest / "config.toml")
    heldout = evaluate_policy(cfg, dest / "policy.pt", body, plan)
    done = {
        "body": body, "seed": seed, "runner": "distributed", "run": cfg.run, "preset": plan.preset,
        "policy": "best.pt" if policy == paths.best else "policy.pt",
        "env_steps": last_env_steps(*logs), "wall_s": train_wall_s(spans),
        "heldout": heldout, "test_seed": plan.eval_seed, "test_episodes": plan.eval_episodes,
        "evaluator": {"seed": cfg.evaluator.seed, "episodes": cfg.evaluator.episodes},
        "evals": [{k: e[k] for k in ("version", "env_steps", "train_wall_s", "success_rate", "gap_pass_rate",
                                     "collision_rate")} for e in evals],
        "best_eval": best_of(evals),
        "steps_to_80": first_reaching(evals, "env_steps"), "wall_s_to_80": first_reaching(evals, "train_wall_s"),
    }
    (dest / "done.json").write_text(json.dumps(done, indent=1))
    return done


def run_distributed(cfg_file: Path | None, plan: ExperimentPlan, out: Path, steps: int, actors: int,
                    progress) -> dict:
    """Every body x seed not done yet, one `mac up` at a time (run folders under the config's run_dir); then the
    outputs from every finished run."""
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(cfg_file, {}, preset=plan.preset)
    run_dir = Path(cfg.run_dir)
    save_config(cfg, out)
    (out / "plan.json").write_text(json.dumps({**dataclasses.asdict(plan), "runner": "distributed",
                                               "steps": steps, "actors": actors}, indent=1))
    t0 = time.monotonic()
    for body, seed in plan.run_names():
        if (run_folder(out, body, seed) / "done.json").exists():
            refresh_times(run_folder(out, body, seed) / "done.json", run_dir)
            continue
        folder = train_run(cfg_file, plan, body, seed, steps, actors, run_dir, progress)
        progress(f"{body} s{seed}: test block")
        finish_run(plan, body, seed, folder, out)
        write_outputs(cfg, plan, out, finished_runs(out), time.monotonic() - t0)
    return write_outputs(cfg, plan, out, finished_runs(out), time.monotonic() - t0)


def refresh_times(done_file: Path, run_dir: Path) -> None:
    """Recount a finished run's training wall time from its logs (no new evaluation)."""
    done = json.loads(done_file.read_text())
    folder = run_dir / done["run"]
    spans = sessions(folder / "supervisor.log", run_dir / f"{done['run']}.experiment.log")
    if not spans or not (folder / "evaluator" / "evals.jsonl").exists():
        return
    times = [json.loads(line)["time"] for line in (folder / "evaluator" / "evals.jsonl").read_text().splitlines()
             if line.strip()]
    for e, t in zip(done["evals"], times, strict=False):
        e["train_wall_s"] = train_wall_s(spans, t)
    done["wall_s"] = train_wall_s(spans)
    done["wall_s_to_80"] = first_reaching(done["evals"], "train_wall_s")
    done_file.write_text(json.dumps(done, indent=1))


def write_outputs(cfg: RunConfig, plan: ExperimentPlan, out: Path, runs: list[dict], wall_s: float) -> dict:
    summary = {"plan": dataclasses.asdict(plan), "runner": "distributed", "wall_s_this_part": wall_s,
               "runs": [{k: v for k, v in r.items() if k != "evals"} for r in runs],
               "heldout": aggregate(runs, "heldout"), "best_seed": {}}
    for body in {r["body"] for r in runs}:
        b = max((r for r in runs if r["body"] == body), key=lambda r: (r["heldout"]["success_rate"],
                                                                         r["heldout"]["mean_return"]))
        src = run_folder(out, body, b["seed"])
        shutil.copyfile(src / "policy.pt", out / f"{body}.pt")
        shutil.copyfile(src / "config.toml", out / f"{body}.toml")
        summary["best_seed"][body] = b["seed"]
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    plots = make_plots(out, runs)
    if "squeezable" in summary["best_seed"]:
        try:
            make_gif(cfg, out / "squeezable.pt", "squeezable", plan, out / "squeeze.gif")
        except Exception as exc:  # noqa: BLE001 - a missing GIF must not lose the experiment's figures
            log.warning("no GIF: %s", exc)
    write_report(out, plan, summary, runs, plots)
    return summary


def make_plots(out: Path, runs: list[dict]) -> list[str]:
    """Held-out success (the evaluator's block) against env steps and against training wall time, per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for r in sorted(runs, key=lambda r: (MORPHOLOGIES.index(r["body"]), r["seed"])):
        ev = r["evals"]
        if not ev:
            continue
        style = ("-", "--", ":")[r["seed"] % 3]
        label = f"{r['body']} s{r['seed']}"
        a1.plot([e["env_steps"] for e in ev], [e["success_rate"] for e in ev], style, color=COLORS[r["body"]],
                label=label)
        a2.plot([e["train_wall_s"] / 60 for e in ev], [e["success_rate"] for e in ev], style,
                color=COLORS[r["body"]], label=label)
    a1.set_xlabel("env steps")
    a2.set_xlabel("training wall time (min)")
    for a in (a1, a2):
        a.set_ylabel("held-out success (evaluator)")
        a.set_ylim(-0.02, 1.02)
        a.axhline(TARGET, color="k", lw=0.6, ls=":")
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "heldout_curve.png", dpi=100)
    plt.close(fig)
    return ["heldout_curve.png"]


def _mean_sd(xs: list[float]) -> str:
    return f"{np.mean(xs):.2f} ± {np.std(xs):.2f}" if xs else "-"


def write_report(out: Path, plan: ExperimentPlan, summary: dict, runs: list[dict], plots: list[str]) -> None:
    lines = [f"# Experiment `{plan.name}` (distributed runner)", "",
             f"Preset `{plan.preset}`; every run trained by the service (`mac up`: actors, replay, learner, "
             f"evaluator over Zenoh) for at most {plan.teacher_steps:,} env steps. The policy of a run is its "
             "`learner/best.pt` (the best evaluation of the run's evaluator, on its own block of scenes); the "
             f"figures below fly it on {plan.eval_episodes} test scenes from seed {plan.eval_seed}, a block used "
             "for nothing else, normal start, deterministic actor.", "",
             "## Per run", "",
             "| body | seed | env steps | wall time | policy flown | test success | gap passes | collisions | best "
             "evaluator success (at env steps) | env steps to 80 % | wall time to 80 % |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        h = r["heldout"]
        kinds = ", ".join(f"{k} {v}" for k, v in h["collisions_by_kind"].items() if v) or "none"
        be = r.get("best_eval") or {}
        to80 = "-" if r["steps_to_80"] is None else f"{r['steps_to_80']:,}"
        w80 = "-" if r["wall_s_to_80"] is None else f"{r['wall_s_to_80'] / 60:.1f} min"
        lines.append(f"| {r['body']} | {r['seed']} | {r['env_steps']:,} | {r['wall_s'] / 60:.1f} min | "
                     f"{r.get('policy', 'best.pt')} | {h['success_rate']:.2f} | {h['gap_pass_rate']:.2f} | {kinds} | "
                     f"{be.get('success_rate', 0):.2f} ({be.get('env_steps', 0):,}) | {to80} | {w80} |")
    lines += ["", "## Per body (test block)", "",
              "| body | seeds | pooled success | 95 % interval | mean ± sd over seeds | gap passes |",
              "|---|---|---|---|---|---|"]
    for body, a in summary["heldout"].items():
        lo, hi = a["success_ci95"]
        lines.append(f"| {body} | {a['seeds']} | {a['success_rate']:.2f} | {lo:.2f}-{hi:.2f} | "
                     f"{_mean_sd(a['success_per_seed'])} | {a['gap_pass_rate']:.2f} |")
    lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    if (out / "squeeze.gif").exists():
        lines += ["", "![the squeezable policy on a test scene](squeeze.gif)"]
    lines += ["", "## How it was produced", "",
              f"`mac experiment {plan.name} --runner distributed --preset {plan.preset} --seeds {plan.seeds} "
              f"--bodies {','.join(plan.bodies)} --steps {plan.teacher_steps}`; each run's settings are in "
              "`<body>.toml` and `runs/<body>-s<seed>/config.toml`."]
    (out / "report.md").write_text("\n".join(lines) + "\n")
