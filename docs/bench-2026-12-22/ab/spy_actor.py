"""py-spy on actor/0 of the bench's 2x4 layout (nice 5) for 20 s.

.venv/bin/pip install py-spy   # root, for ptrace
.venv/bin/python docs/bench-2026-12-22/ab/spy_actor.py OUT.txt
"""

import subprocess
import sys
import time

from cpu_split import system_2x4  # beside this script

from benchmarks.figures import number
from common.config import load_config

cfg = load_config(sys.argv[2] if len(sys.argv) > 2 else None)
with system_2x4(cfg, "spy") as run:
    run.wait(lambda: number(run.stats("learner"), "updates") > 20, 240)
    time.sleep(3)
    pid = next(c.proc.pid for c in run.sup.children if c.service == "actor" and c.id == "0")
    subprocess.run(
        [
            sys.executable.replace("python", "py-spy"),
            "record",
            "-p",
            str(pid),
            "-d",
            "20",
            "-r",
            "200",
            "--threads",
            "--idle",
            "-f",
            "raw",
            "-o",
            sys.argv[1],
        ],
        check=False,
    )
