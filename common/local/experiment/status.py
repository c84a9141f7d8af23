"""Where an experiment stands, from its files alone: each run's done.json or progress.json.

A run in flight rewrites its `progress.json` (`ProgressFile`); `experiment_status` reads them and the
done.json files. Light on purpose (`mac status --experiment` imports it): no torch, no gymnasium, no mujoco.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

from common.local.experiment.plan import run_folder
from common.persist import atomic_write
from common.runtime.runlock import pid_alive

log = logging.getLogger(__name__)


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
            folder = run_folder(out, body, seed)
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
