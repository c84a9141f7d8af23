"""A/B in turns: the system layout 2x4 (bench's narrow limiter window) with the actors' niceness and the learner's
torch threads varied."""

import json
import sys
import tempfile
from pathlib import Path

from benchmarks.figures import bare_env_and_encode, bare_learner_updates_per_s, system_figures, system_limit
from common.config import load_config

tmp = Path(tempfile.mkdtemp(prefix="mac-ab-"))
variants = {
    "base": "",
    "actor_nice5": "[actor]\nnice = 5\n",
    "actor_nice10": "[actor]\nnice = 10\n",
    "learner_threads2": "[learner]\ntorch_threads = 2\n",
}
names = sys.argv[2].split(",")
for r in range(int(sys.argv[1])):
    cfg0 = load_config(None)
    parts = bare_env_and_encode(cfg0, 1000)
    upd = bare_learner_updates_per_s(cfg0, 1000)
    lim = system_limit(cfg0, parts, upd)["steps_per_s"]
    print(json.dumps({"round": r, "bare_limit": lim, "bare_updates": upd, **parts}), flush=True)
    for name in names:
        p = tmp / f"{name}.toml"
        p.write_text(variants[name])
        cfg = load_config(p)
        f = system_figures(cfg, tmp, 2, 15.0, envs_per_actor=4)
        print(json.dumps({"round": r, "variant": name, **f}), flush=True)
