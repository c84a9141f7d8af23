"""The compose stack for real: deploy/compose-test.sh (podman, podman-compose) from pytest.

It builds images and trains for a minute or more, so it runs only when asked: MAC_COMPOSE_TEST=1 and a podman
that can run containers (`make compose-test` runs the same script without pytest; `.ci/run` calls that).
"""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from tests.integration.conftest import ROOT

SCRIPT = ROOT / "deploy" / "compose-test.sh"


def _skip_reason() -> str | None:
    if os.environ.get("MAC_COMPOSE_TEST") != "1":
        return "the compose stack test builds images and runs containers: set MAC_COMPOSE_TEST=1 (or make compose-test)"
    if shutil.which("podman") is None:
        return "podman is not installed (apt-get install -y podman podman-compose debootstrap)"
    probe = subprocess.run(["bash", str(SCRIPT), "--can-run"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    if probe.returncode != 0:
        return f"podman cannot run containers here: {probe.stderr.strip()[-300:]}"
    return None


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_compose_stack_trains_stops_and_resumes():
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    out = subprocess.run(["bash", str(SCRIPT)], cwd=ROOT, capture_output=True, text=True, timeout=3500,
                         env={**os.environ, "MAC_COMPOSE_MEASURE": "0"})
    assert out.returncode == 0, f"deploy/compose-test.sh failed:\n{out.stderr[-6000:]}"
    assert "every service moving" in out.stderr
    assert "one per certificate; each container holds its own identity and runs as mac" in out.stderr
    assert "bus locked:" in out.stderr
    assert "stopped cleanly" in out.stderr and "resumed after" in out.stderr
    assert "PASSED" in out.stderr


# ------------------------------------------------------------------------------ static checks (every make test)
def test_dockerfile_takes_a_base_and_drops_root_under_tini():
    text = (ROOT / "deploy" / "Dockerfile").read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert lines[0] == "ARG BASE=python:3.11-slim", "a user with a registry gets the official base"
    assert [ln for ln in lines if ln.startswith("FROM")] == ["FROM ${BASE} AS deps", "FROM ${BASE}"]
    # The build's EGL check runs as mac; the container starts as root only for deploy/entrypoint.sh, which
    # copies the service's own key and then runs the service as mac (setpriv).
    assert [ln for ln in lines if ln.startswith("USER")] == ["USER mac", "USER root"]
    assert 'ENTRYPOINT ["tini", "--", "sh", "/opt/mac/deploy/entrypoint.sh"]' in lines, "PID 1 forwards SIGTERM"
    entry = (ROOT / "deploy" / "entrypoint.sh").read_text()
    assert entry.rstrip().splitlines()[-1].startswith("exec setpriv --reuid=\"$user\""), "every path drops root"
    assert "python -m common.gym_plugin" in text
    assert "torch==2.13.0" in text and "download.pytorch.org/whl/cpu" in text  # never the CUDA build
    # deploy/local (a torch wheel, a CA bundle) feeds the build stage only.
    final = lines[lines.index("FROM ${BASE}"):]
    assert not any(ln.startswith(("COPY deploy/local", "COPY deploy deploy", "COPY . ")) for ln in final), final


def test_scripts_parse_and_know_their_settings():
    for script in ("compose-test.sh", "build-base.sh", "podman/env.sh", "entrypoint.sh", "actor-entrypoint.sh"):
        out = subprocess.run(["bash", "-n", str(ROOT / "deploy" / script)], capture_output=True, text=True)
        assert out.returncode == 0, (script, out.stderr)
    conf = (ROOT / "deploy" / "podman" / "containers.conf").read_text()
    assert 'runtime = "runc"' in conf and "nofile=" in conf and "nproc=" in conf
    assert "compose-test:" in (ROOT / "Makefile").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make compose-test" in ci and "SKIPPED" in ci
