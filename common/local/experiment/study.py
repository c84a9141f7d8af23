"""The co-design study over an experiment's finished runs (`mac experiment NAME --study codesign`): every run's
policy flown at each gap width of the sweep, the scripted pilot on every body as the ceiling, each body's best
seed under the robustness conditions; then summary.json's "codesign" part, report.md's co-design section and
the plots. Either runner's runs: the study only reads their files. Resumable.

    runs/<body>-s<seed>/sweep.json   the run's policy: one row per width (`common.agent.sweep.sweep_row`)
    scripted/<body>-sweep.json       the scripted pilot on the body, the same scenes
    robustness/<body>.json           the body's best seed, one row per condition (`sweep.CONDITIONS`)
    codesign_*.png                   the plots (study_report.py)

Each file records its settings (scenes, episodes, time limit, policy); while they match, the rows it holds are
kept and only missing ones are flown, one file write per row: an interrupted study resumes at the next width,
and a width added later costs only that width. Other settings start the file afresh.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

from common.agent.evaluate import evaluate, evaluate_scripted
from common.agent.sweep import CONDITIONS, PROFILE_EDGES, SWEEP_WIDTHS, pool_rows, robustness_row, sweep_row
from common.config import STUDY_SEEDS, RunConfig, load_config
from common.local.experiment.heldout import heldout_env
from common.local.experiment.plan import run_folder
from common.nets.policy_file import load_policy
from common.persist import atomic_write
from common.sim.env import body_width_m
from common.sim.registration import MAX_EPISODE_STEPS, MORPHOLOGIES

log = logging.getLogger(__name__)
STUDIES = ("codesign",)
REPORT_SECTION = "## Co-design study"  # report.md's section the study writes (from this heading to the end)


@dataclasses.dataclass(frozen=True)
class StudyPlan:
    """What the study flies: `episodes` scenes from `seed` at each of `widths`, and `robust_episodes` scenes per
    robustness condition (0: no robustness table), every episode up to `max_steps` policy steps."""

    widths: tuple[float, ...] = SWEEP_WIDTHS
    episodes: int = 100
    seed: int = STUDY_SEEDS
    max_steps: int = MAX_EPISODE_STEPS
    robust_episodes: int = 100

    def __post_init__(self) -> None:
        if not self.widths or any(w <= 0.0 for w in self.widths) or len(set(self.widths)) != len(self.widths):
            raise ValueError(f"widths: distinct gap widths in metres, got {self.widths}")
        if self.episodes < 1 or self.robust_episodes < 0 or self.max_steps < 1:
            raise ValueError(f"episodes >= 1, robust_episodes >= 0, max_steps >= 1; got {self.episodes}, "
                             f"{self.robust_episodes}, {self.max_steps}")


def finished_runs(out: Path) -> list[dict]:
    """The done.json of every finished run in the results folder, by body then seed."""
    runs = [json.loads(p.read_text()) for p in (Path(out) / "runs").glob("*/done.json")]
    return sorted(runs, key=lambda r: (MORPHOLOGIES.index(r["body"]), r["seed"]))


def run_policy(out: Path, done: dict) -> tuple[Path, RunConfig]:
    """The policy file a finished run is judged by and the config its envs come from: the distributed runner's
    policy.pt and its own config.toml, or the local runner's student and the experiment's config.toml."""
    folder = run_folder(out, done["body"], done["seed"])
    if done.get("runner") == "distributed":
        return folder / "policy.pt", load_config(folder / "config.toml")
    return folder / "student" / "student.pt", load_config(Path(out) / "config.toml")


def policy_digest(path: Path) -> str:
    """The policy file's content (SHA-256, 16 hex digits): rows flown for one policy are not kept for another
    written at the same path (a run trained further)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def run_steps(done: dict) -> int:
    """A finished run's env steps: the service's, or the local runner's teacher plus student steps."""
    if "env_steps" in done:
        return int(done["env_steps"])
    return int(done.get("teacher_steps", 0)) + int(done.get("student_env_steps", 0))


def _rows(path: Path, settings: dict, keys: list, key_of: Callable[[dict], object],
          compute: Callable[[object], dict]) -> list[dict]:
    """The rows for `keys`: those `path` holds under the same settings, the others computed (each with its
    `wall_s`) and written at once. Returned in the order of `keys`."""
    settings = json.loads(json.dumps(settings))  # as read back: tuples become lists
    held: dict = {}
    if path.exists():
        try:
            blob = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            log.warning("%s unreadable (%s): flown again", path, exc)
            blob = {}
        if blob.get("settings") == settings:
            held = {key_of(r): r for r in blob["rows"]}
        elif blob:
            log.info("%s: other settings, flown again", path)
    for k in keys:
        if k in held:
            continue
        t0 = time.monotonic()
        row = compute(k)
        row["wall_s"] = time.monotonic() - t0
        held[k] = row
        text = json.dumps({"settings": settings, "rows": list(held.values())}, indent=1)
        atomic_write(path, lambda tmp, text=text: tmp.write_text(text), keep_previous=False)
    return [held[k] for k in keys]


def sweep_policy(out: Path, done: dict, study: StudyPlan, progress: Callable[[str], None]) -> list[dict]:
    """One finished run's policy at every width of the study (resumable: runs/<body>-s<seed>/sweep.json)."""
    body, seed = done["body"], done["seed"]
    path, cfg = run_policy(out, done)
    pol = load_policy(path)
    settings = {"policy": str(path.relative_to(out)), "policy_sha256": policy_digest(path), "body": body,
                "episodes": study.episodes, "seed": study.seed, "max_steps": study.max_steps,
                "profile_edges_m": PROFILE_EDGES}

    def at(width: float) -> dict:
        progress(f"{body} s{seed}: gap {width:.2f} m, {study.episodes} scenes")
        res = evaluate(pol.act, lambda: heldout_env(cfg, pol, body, study.max_steps, gap_width=width),
                       study.episodes, study.seed, n_envs=cfg.eval.n_envs, keep_trace=True)
        return sweep_row(res, width, body_width_m(body))

    return _rows(run_folder(out, body, seed) / "sweep.json", settings, list(study.widths),
                 lambda r: r["gap_width_m"], at)


def sweep_scripted(out: Path, cfg: RunConfig, body: str, study: StudyPlan,
                   progress: Callable[[str], None]) -> list[dict]:
    """The scripted pilot on `body` at every width, the same scenes (resumable: scripted/<body>-sweep.json)."""
    settings = {"policy": "scripted", "body": body, "episodes": study.episodes, "seed": study.seed,
                "max_steps": study.max_steps, "profile_edges_m": PROFILE_EDGES}

    def at(width: float) -> dict:
        progress(f"scripted pilot on {body}: gap {width:.2f} m")
        def make():
            return cfg.env.make(morphology=body, obs_mode="state", start_curriculum=0.0,
                                max_episode_steps=study.max_steps, gap_width=width)

        return sweep_row(evaluate_scripted(make, study.episodes, study.seed, keep_trace=True), width,
                         body_width_m(body))

    return _rows(Path(out) / "scripted" / f"{body}-sweep.json", settings, list(study.widths),
                 lambda r: r["gap_width_m"], at)


def robustness_policy(out: Path, done: dict, study: StudyPlan, progress: Callable[[str], None]) -> dict:
    """A finished run's policy under every robustness condition (resumable: robustness/<body>.json)."""
    body, seed = done["body"], done["seed"]
    path, cfg = run_policy(out, done)
    pol = load_policy(path)
    rel = str(path.relative_to(out))
    settings = {"policy": rel, "policy_sha256": policy_digest(path), "body": body, "episodes": study.robust_episodes,
                "seed": study.seed, "max_steps": study.max_steps}
    by_name = {c.name: c for c in CONDITIONS}

    def under(name: str) -> dict:
        cond = by_name[name]
        if cond.depth_only and pol.obs_mode != "depth":
            return robustness_row(cond, None)
        progress(f"{body} s{seed}: {name}")
        res = evaluate(pol.act, lambda: heldout_env(cfg, pol, body, study.max_steps, **cond.env),
                       study.robust_episodes, study.seed, n_envs=cfg.eval.n_envs)
        return robustness_row(cond, res)

    rows = _rows(Path(out) / "robustness" / f"{body}.json", settings, list(by_name), lambda r: r["condition"], under)
    return {"body": body, "seed": seed, "policy": rel, "conditions": rows}


def best_seeds(out: Path, runs: list[dict], pooled_by_run: dict) -> dict[str, int]:
    """Each body's best seed: the one the experiment copied as <body>.pt (summary.json's best_seed), else the
    seed of highest mean success over the sweep."""
    try:
        chosen = json.loads((Path(out) / "summary.json").read_text()).get("best_seed", {})
    except (OSError, json.JSONDecodeError):
        chosen = {}
    best = {}
    for body in dict.fromkeys(r["body"] for r in runs):
        seeds = [r["seed"] for r in runs if r["body"] == body]
        if chosen.get(body) in seeds:
            best[body] = chosen[body]
        else:
            best[body] = max(seeds, key=lambda s: sum(w["success_rate"] for w in pooled_by_run[(body, s)]))
    return best


def run_study(out: Path, study: StudyPlan, progress: Callable[[str], None] = lambda _m: None) -> dict:
    """Sweep every finished run, the scripted pilot per body and each body's best seed under the robustness
    conditions; write summary.json's "codesign" part, report.md's co-design section and the plots."""
    import torch

    out = Path(out)
    runs = finished_runs(out)
    if not runs:
        raise FileNotFoundError(f"{out} holds no finished run (runs/*/done.json): train them first")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batches of 8 small images: one thread is fastest, and many on contended cores crawl
    try:
        return _run_study(out, runs, study, progress)
    finally:
        torch.set_num_threads(threads)


def _run_study(out: Path, runs: list[dict], study: StudyPlan, progress: Callable[[str], None]) -> dict:
    from common.local.experiment.study_report import write_study_outputs

    t0 = time.monotonic()
    cfg = load_config(out / "config.toml")
    sweeps = {(r["body"], r["seed"]): sweep_policy(out, r, study, progress) for r in runs}
    bodies = list(dict.fromkeys(r["body"] for r in runs))
    scripted = {b: sweep_scripted(out, cfg, b, study, progress) for b in bodies}
    robust = {}
    if study.robust_episodes:
        best = best_seeds(out, runs, sweeps)
        robust = {b: robustness_policy(out, next(r for r in runs if (r["body"], r["seed"]) == (b, s)), study,
                                       progress) for b, s in best.items()}
    codesign = {
        "settings": {**dataclasses.asdict(study), "profile_edges_m": list(PROFILE_EDGES)},
        "body_width_m": {b: body_width_m(b) for b in bodies},
        "runs": [{"body": r["body"], "seed": r["seed"], "steps": run_steps(r), "train_wall_s": r.get("wall_s"),
                  "policy": str(run_policy(out, r)[0].relative_to(out)), "sweep": sweeps[(r["body"], r["seed"])]}
                 for r in runs],
        "bodies": {b: pool_rows([sweeps[(r["body"], r["seed"])] for r in runs if r["body"] == b]) for b in bodies},
        "scripted": scripted,
        "robustness": robust,
        "wall_s_this_part": time.monotonic() - t0,
    }
    codesign["wall_s"] = {
        "training": sum(r["train_wall_s"] or 0.0 for r in codesign["runs"]),
        "sweeps": sum(w["wall_s"] for r in codesign["runs"] for w in r["sweep"]),
        "scripted": sum(w["wall_s"] for rows in scripted.values() for w in rows),
        "robustness": sum(c["wall_s"] for b in robust.values() for c in b["conditions"]),
    }
    write_study_outputs(out, codesign)
    return codesign
