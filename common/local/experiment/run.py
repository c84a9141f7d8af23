"""The experiment's runs: for each body x seed, teacher -> student -> held-out evaluation. Resumable.

A run without done.json is redone (from its teacher when teacher/done.json shows that one finished);
finished runs are kept. `jobs` > 1 trains that many runs at once, one process each.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from common.config import RunConfig, save_config
from common.local.distill import Distiller
from common.local.experiment.heldout import evaluate_policy
from common.local.experiment.plan import ExperimentPlan, run_config, run_folder
from common.local.experiment.report import write_outputs
from common.local.experiment.status import ProgressFile
from common.local.teacher import TeacherTrainer
from common.nets.policy_file import load_policy

log = logging.getLogger(__name__)


def run_one(cfg: RunConfig, plan: ExperimentPlan, body: str, seed: int, folder: Path,
            progress: Callable[[str], None] = lambda _m: None) -> dict:
    """Teacher, then student, for one body and seed; writes folder/done.json and returns it."""
    t0 = time.monotonic()
    watch = ProgressFile(folder)
    rcfg = run_config(cfg, plan, body)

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

    teacher_done = folder / "teacher" / "done.json"
    if teacher_done.exists():  # a finished teacher is kept when only the student is redone
        tdone = json.loads(teacher_done.read_text())
    else:
        trainer = TeacherTrainer.from_config(rcfg, seed=seed, out=folder / "teacher")
        trainer.train(lambda done, st: on_teacher(done, st, trainer))
        tdone = {"steps": trainer.steps, "wall_s": time.monotonic() - t0,
                 "evals": [{"steps": e["steps"], **e["eval"]} for e in trainer.evals]}
        teacher_done.write_text(json.dumps(tdone, indent=1))
    t1 = time.monotonic()
    teacher = load_policy(folder / "teacher" / "teacher.pt")
    d = Distiller.from_config(rcfg, teacher, seed=seed, out=folder / "student")
    watch.update(phase="student", steps=0, of=plan.distill_rounds, heldout_success=None, heldout_at=None)
    d.run(progress=on_round)
    d.close()
    watch.update(phase="final evaluation", steps=0, of=0)
    # the final figures at the evaluation time limit of the paper's episodes (1 000 steps)
    student_eval = evaluate_policy(rcfg, folder / "student" / "student.pt", body, plan)
    teacher_eval = evaluate_policy(rcfg, folder / "teacher" / "teacher.pt", body, plan)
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


def _run_in_worker(cfg: RunConfig, plan: ExperimentPlan, body: str, seed: int, folder: Path) -> dict:
    import torch

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run_one(cfg, plan, body, seed, folder)


def _clear_unfinished(folder: Path, body: str, seed: int) -> None:
    """Remove what an unfinished run left, but a finished teacher."""
    keep_teacher = (folder / "teacher" / "done.json").exists()
    log.info("%s s%d: unfinished, redone%s", body, seed, " from its finished teacher" if keep_teacher else "")
    for child in folder.iterdir():
        if not (keep_teacher and child.name == "teacher"):
            shutil.rmtree(child) if child.is_dir() else child.unlink()


def run_experiment(cfg: RunConfig, plan: ExperimentPlan, out: Path, progress: Callable[[str], None],
                   jobs: int = 1) -> dict:
    """Every body x seed not done yet; `jobs` > 1 trains that many runs at once, one process each."""
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out)
    (out / "plan.json").write_text(json.dumps(dataclasses.asdict(plan), indent=1))
    t0 = time.monotonic()
    results: dict[tuple[str, int], dict] = {}
    todo = []
    for body, seed in plan.run_names():
        folder = run_folder(out, body, seed)
        done_file = folder / "done.json"
        if done_file.exists():
            log.info("%s s%d: done before, kept", body, seed)
            results[(body, seed)] = json.loads(done_file.read_text())
            continue
        if folder.exists():
            _clear_unfinished(folder, body, seed)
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
