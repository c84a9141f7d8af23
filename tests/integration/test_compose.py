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
    assert "stopped cleanly" in out.stderr and "resumed after" in out.stderr
    assert "PASSED" in out.stderr
