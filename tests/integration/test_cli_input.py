"""Bad CLI input is a one-line usage error naming the option (exit code 2), never a traceback, and starts nothing."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.integration.conftest import ROOT


def mac(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "COLUMNS": "80"}
    return subprocess.run([sys.executable, "-m", "mac.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=env)


def _files(tmp_path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 4)  # not UTF-8
    unicode_run = tmp_path / "unicode.toml"
    unicode_run.write_text('run = "r\u00e9sum\u00e9"\n', encoding="utf-8")  # isalnum() but not a Zenoh key
    small = tmp_path / "small.toml"
    small.write_text('run = "small"\n[bus]\nmax_message_size = 100\n')
    return {"binary": binary, "unicode": unicode_run, "small": small}


# (case, argv after `mac`, a pattern the one error line must match)
CASES = [
    ("run-path", ["up", "--run", "../../etc"], r"--run: .*'\.\./\.\./etc'"),
    ("run-unicode-option", ["up", "--run", "r\u00e9sum\u00e9"], r"--run: .*'r\u00e9sum\u00e9'"),
    ("run-unicode-config", ["up", "--config", "{unicode}"], r"run = 'r\u00e9sum\u00e9' .*ASCII"),
    ("binary-config", ["up", "--config", "{binary}"], r"cannot read config .*binary\.toml.*UTF-8"),
    ("binary-config-show", ["config", "--config", "{binary}"], r"cannot read config .*binary\.toml.*UTF-8"),
    ("small-message-size", ["up", "--config", "{small}"], r"bus\.max_message_size = 100 .*at least"),
    ("status-run-path", ["status", "--run", "../../etc", "--once"], r"--run: .*'\.\./\.\./etc'"),
    ("down-run-path", ["down", "--run", "../../etc"], r"--run: .*'\.\./\.\./etc'"),
]


@pytest.mark.parametrize("case, argv, pattern", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_a_one_line_usage_error(tmp_path, case, argv, pattern):
    files = _files(tmp_path)
    run_dir = tmp_path / "runs"
    argv = [a.format(**files) for a in argv]
    if argv[0] in ("up", "status", "down"):
        argv += ["--run-dir", str(run_dir)]
    if argv[0] == "up":
        argv += ["--detach", "--actors", "1"]
    out = mac(*argv)
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    assert out.returncode == 2, (out.returncode, out.stderr[-3000:])
    lines = [ln for ln in out.stderr.splitlines() if re.search(pattern, ln)]
    assert lines, f"no single line of stderr matches {pattern!r}:\n{out.stderr}"
    assert lines[0].lstrip().startswith("Error:"), lines[0]
    assert not run_dir.exists() or not any(run_dir.iterdir())  # nothing was started or written
