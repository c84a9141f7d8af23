"""A/B: the system layout 2x4 at several limiter windows, in turns."""

import json
import sys
import tempfile
from pathlib import Path

from benchmarks.figures import bare_env_and_encode, bare_learner_updates_per_s, system_figures, system_limit
from common.config import load_config

cfg = load_config(None)
tmp = Path(tempfile.mkdtemp(prefix="mac-ab-"))
ebs = [float(x) for x in sys.argv[2].split(",")]
for r in range(int(sys.argv[1])):
    parts = bare_env_and_encode(cfg, 1000)
    upd = bare_learner_updates_per_s(cfg, 1000)
    lim = system_limit(cfg, parts, upd)["steps_per_s"]
    print(json.dumps({"round": r, "bare_limit": lim}), flush=True)
    for eb in ebs:
        f = system_figures(cfg, tmp, 2, 15.0, envs_per_actor=4, error_buffer=eb)
        print(json.dumps({"round": r, "error_buffer": eb, **f}), flush=True)
