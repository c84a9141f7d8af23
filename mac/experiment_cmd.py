"""`mac experiment`: the paper's experiment (fixed vs squeezable, plus fixed-h) over seeds; resumable."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer

from common.config import STUDY_SEEDS, STUDY_WIDTHS, TEST_SEEDS, ConfigError, DistillConfig, EvalConfig, load_config
from common.sim.registration import MAX_EPISODE_STEPS, MORPHOLOGIES

log = logging.getLogger("mac.experiment")
DISTILL, EVAL = DistillConfig(), EvalConfig()  # the defaults of [distill] and [eval]


def experiment(
    name: Annotated[str, typer.Argument(help="Experiment name: results go to --out (default results/NAME).")],
    preset: Annotated[str | None, typer.Option(help="Local runner: mac (the recommended recipe) or paper (Table 1 and "
                                                    "its rules); distributed: pixels (default) or any preset.")
                      ] = None,
    runner: Annotated[str, typer.Option(help="local: teacher -> DAgger student in one process per run; distributed: "
                                             "the service itself (mac up) trains each run.")] = "local",
    actors: Annotated[int, typer.Option(help="Distributed runner: actor processes per run.", min=1)] = 2,
    seeds: Annotated[int, typer.Option(help="Seeds per body.", min=1)] = 3,
    bodies: Annotated[str, typer.Option(help=f"Comma-separated: {', '.join(MORPHOLOGIES)}.")] = ",".join(MORPHOLOGIES),
    teacher_steps: Annotated[int | None, typer.Option("--steps", "--teacher-steps",
                                                      help="Teacher env steps per run (default: the preset's); "
                                                           "distributed: env steps per run (default 300 000).",
                                                      min=1)] = None,
    distill_rounds: Annotated[int, typer.Option(help="DAgger rounds per run.", min=1)] = DISTILL.rounds,
    distill_steps: Annotated[int, typer.Option(help="Env steps per DAgger round.", min=8)] = DISTILL.steps_per_round,
    eval_episodes: Annotated[int, typer.Option(help="Held-out scenes per evaluation.", min=1)] = EVAL.episodes,
    eval_seed: Annotated[int | None, typer.Option(
        help=f"First held-out scene's seed (never used in training); default: {EVAL.seed} (the tuning block) for the "
             f"local runner, {TEST_SEEDS} (the test block) for the distributed one.")] = None,
    eval_max_steps: Annotated[int, typer.Option(help="Time limit of a held-out episode.",
                                                min=1)] = MAX_EPISODE_STEPS,
    config: Annotated[Path | None, typer.Option(help=r"TOML config over the preset (\[env], \[agent], ...).")] = None,
    out: Annotated[Path | None, typer.Option(help="Results folder (default results/NAME).")] = None,
    proprio: Annotated[bool, typer.Option(
        help="Students also see velocity, roll/pitch, previous action.")] = DISTILL.proprio,
    jobs: Annotated[int, typer.Option(help="Runs trained at once, one process each (about one core each).",
                                      min=1)] = 1,
    study: Annotated[str | None, typer.Option(
        help="codesign: once the runs are trained, fly every run's policy at each of --widths (and the scripted "
             "pilot as the ceiling), each body's best seed under the robustness conditions; adds the co-design "
             "part to summary.json and report.md, codesign_*.png and robustness.md.")] = None,
    widths: Annotated[str, typer.Option(help="Study: gap widths in metres, comma separated.")
                      ] = ",".join(f"{w:.2f}" for w in STUDY_WIDTHS),
    width_episodes: Annotated[int, typer.Option(help="Study: scenes per gap width (the same scenes at each).",
                                                min=1)] = 100,
    robust_episodes: Annotated[int, typer.Option(help="Study: scenes per robustness condition; 0: no robustness "
                                                      "table.", min=0)] = 100,
    study_seed: Annotated[int, typer.Option(help="Study: first scene's seed (a block used for nothing else).")
                          ] = STUDY_SEEDS,
) -> None:
    """Train teacher and student for every body x seed, evaluate on held-out scenes, write the report.

    Finished runs are kept; an interrupted run is redone from scratch, so it can be carried out in parts. With
    --study codesign the study follows; a width or condition already flown for a run is kept, not flown again.
    """
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from common.local.experiment.plan import ExperimentPlan
    from common.local.experiment.run import run_experiment
    from common.local.experiment.study import STUDIES, StudyPlan
    from mac.study_cmd import parse_widths

    if runner not in ("local", "distributed"):
        raise typer.BadParameter(f"runner: local or distributed, got {runner!r}", param_hint="--runner")
    if study is not None and study not in STUDIES:
        raise typer.BadParameter(f"study: one of {list(STUDIES)}, got {study!r}", param_hint="--study")
    study_plan = StudyPlan(parse_widths(widths), width_episodes, study_seed, eval_max_steps, robust_episodes) \
        if study else None
    preset = preset or ("pixels" if runner == "distributed" else "mac")
    if eval_seed is None:
        eval_seed = TEST_SEEDS if runner == "distributed" else EVAL.seed
    body_list = tuple(b.strip() for b in bodies.split(",") if b.strip())
    bad = [b for b in body_list if b not in MORPHOLOGIES]
    if bad or not body_list:
        raise typer.BadParameter(f"unknown bodies {bad}; choose from {list(MORPHOLOGIES)}", param_hint="--bodies")
    try:
        cfg = load_config(config, {}, preset=preset)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc
    if runner == "distributed":
        teacher_steps = teacher_steps or 300_000
    plan = ExperimentPlan(name, preset, body_list, seeds, teacher_steps or cfg.teacher.steps, distill_rounds,
                          distill_steps, eval_episodes, eval_seed, eval_max_steps, proprio)
    folder = out or Path("results") / name
    if runner == "distributed":
        from mac.experiment_distributed import run_distributed

        with Progress(SpinnerColumn(), TextColumn("[bold]experiment[/] {task.description}"),
                      TimeElapsedColumn()) as bar:
            task = bar.add_task("starting", total=None)
            summary = run_distributed(config, plan, folder, plan.teacher_steps, actors,
                                      lambda msg: bar.update(task, description=msg))
            extra = _study(folder, study_plan, lambda msg: bar.update(task, description=msg))
        typer.echo(json.dumps({"out": str(folder), "runner": "distributed",
                               "heldout": {b: a["success_rate"] for b, a in summary["heldout"].items()}, **extra}))
        return
    with Progress(SpinnerColumn(), TextColumn("[bold]experiment[/] {task.description}"), TimeElapsedColumn()) as bar:
        task = bar.add_task("starting", total=None)
        summary = run_experiment(cfg, plan, folder, lambda msg: bar.update(task, description=msg), jobs=jobs)
        extra = _study(folder, study_plan, lambda msg: bar.update(task, description=msg))
    typer.echo(json.dumps({"out": str(folder), "student": {b: a["success_rate"] for b, a in summary["student"].items()},
                           "teacher": {b: a["success_rate"] for b, a in summary["teacher"].items()}, **extra}))


def _study(folder: Path, study_plan, progress) -> dict:
    """Run the study (if any) over the experiment's finished runs; its pooled success per body and width."""
    if study_plan is None:
        return {}
    from common.local.experiment.study import run_study

    codesign = run_study(folder, study_plan, progress)
    return {"codesign": {b: {f"{w['gap_width_m']:.2f}": w["success_rate"] for w in rows}
                         for b, rows in codesign["bodies"].items()}}
