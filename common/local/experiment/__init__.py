"""`mac experiment`: every body x seed through teacher (TD3 on privileged state) -> student (DAgger,
the paper's vision actor), held-out evaluation, aggregation, plots, a report. Resumable.

    plan.py     the plan (bodies, seeds, budgets) and the results folder's layout (`run_folder`)
    status.py   the progress file of a run in flight and `experiment_status` (reads files only: no torch)
    heldout.py  the held-out envs and evaluation of a policy file, from the run's [env] section
    run.py      each body x seed: teacher -> student -> held-out evaluation; resumable
    report.py   aggregation, statistics, plots, the GIF, report.md and summary.json
    study.py    `--study codesign` over the finished runs (either runner's): gap-width sweeps, the scripted
                ceiling, robustness; resumable per width (runs/<body>-s<seed>/sweep.json)
    study_report.py  the study's plots, report.md section, summary.json part and robustness table

Layout of `out` (results/NAME)::

    runs/<body>-s<seed>/teacher/   teacher.pt, evals.json, curve.json      (TeacherTrainer)
    runs/<body>-s<seed>/student/   student.pt, distill.json                 (Distiller)
    runs/<body>-s<seed>/done.json  the run's final figures; present = never redone
    runs/<body>-s<seed>/progress.json  where a run in flight is (phase, steps, latest held-out success);
                                   `mac status --experiment results/NAME` reads these (experiment_status)
    plan.json, config.toml, summary.json, report.md, *.png, squeeze.gif, <body>.pt (best seed's student)

A run without done.json is redone (from its teacher when teacher/done.json shows that one finished),
so an interrupted experiment restarts cleanly; finished runs are kept. Delete a run's done.json and
student/ to redo only its student. Evaluation uses scenes from `eval_seed`, which no training uses.

Only the light parts are re-exported here; import `run` and `report` (torch, gymnasium) by their names.
"""

from common.local.experiment.plan import ExperimentPlan, run_folder
from common.local.experiment.status import ProgressFile, experiment_status

__all__ = ["ExperimentPlan", "ProgressFile", "experiment_status", "run_folder"]
