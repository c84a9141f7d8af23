"""`mac up --secure`: a run over mutual TLS with access control; `mac status` as the operator; strangers refused."""

from __future__ import annotations

import json

import pytest

from common.runtime import runlock
from common.wire import bus, protocol
from tests.integration.conftest import wait_until, write_config
from tests.integration.test_mac_up import mac


def test_a_secure_run_trains_and_only_certified_identities_get_in(tmp_path, endpoint):
    config = write_config(tmp_path, endpoint, run="sec", agent={"error_buffer": 1e9},
                          actor={"publish_batch": 16, "publish_interval_s": 0.1})
    run_dir = tmp_path / "runs"
    up = mac("up", "--actors", "1", "--config", str(config), "--detach", "--secure")
    assert up.returncode == 0, up.stderr[-3000:]
    tls = "tls/" + endpoint.split("/", 1)[1]
    try:
        assert f"router {tls}" in up.stdout
        certs = run_dir / "sec" / "certs"
        assert (certs / "ca.pem").exists() and (certs / "operator.key").stat().st_mode & 0o077 == 0
        # Every service reads the run folder as the run's user: no CA key there (nor anywhere mac up keeps one)
        assert not [p for p in (run_dir / "sec").rglob("*") if p.name.startswith("ca") and p.suffix == ".key"]

        def status():
            out = mac("status", "--run", "sec", "--run-dir", str(run_dir), "--json", "--once", "--wait", "3")
            assert out.returncode == 0, out.stderr[-2000:]
            return json.loads(out.stdout.strip().splitlines()[-1])

        wait_until(lambda: (s := status())["learner"].get("updates", 0) > 0
                   and s["actors"] and s["actors"][0].get("env_steps", 0) > 0, 180, "training over mutual TLS")
        s = status()
        assert s["replay"]["rejected"] == 0 and s["replay"]["lost"] == 0
        # From a host without the run's folder (the compose stack, another machine): --certs alone says the bus
        # is secure and where the operator identity is; without it there is no session.
        away = ("status", "--run", "sec", "--run-dir", str(tmp_path / "elsewhere"), "--connect", tls, "--json",
                "--once", "--wait", "3")
        out = mac(*away, "--certs", str(certs))
        assert out.returncode == 0, out.stderr[-2000:]
        assert json.loads(out.stdout.strip().splitlines()[-1])["learner"]["updates"] > 0
        assert mac(*away).returncode == 1
        # plain TCP on the same port, or TLS without a certificate: no session
        with pytest.raises(Exception):  # noqa: B017  (zenoh raises its own ZError)
            bus.open_session(mode="client", connect=[endpoint])
        # an actor's certificate cannot stop the run: control is the operator's alone
        from common.wire.certs import load_identity

        actor = load_identity(certs, "actor-0")
        with bus.open_session(mode="client", connect=[tls], tls=actor.tls) as s_actor:
            for _ in range(5):
                s_actor.put(protocol.Keys("sec").control, protocol.encode_control("shutdown"))
        before = status()["learner"]["updates"]
        wait_until(lambda: status()["learner"]["updates"] > before, 60, "the run going on after the forged shutdown")
        down = mac("down", "--run", "sec", "--run-dir", str(run_dir), "--bus")  # the operator's shutdown
        assert down.returncode == 0, down.stderr[-2000:]
        assert "shutdown sent over the bus" in down.stdout
        assert (run_dir / "sec" / "learner" / "checkpoint.pt").exists()
    finally:
        down = mac("down", "--run", "sec", "--run-dir", str(run_dir))
    assert down.returncode == 0, down.stderr
    assert not runlock.holders(run_dir / "sec")
