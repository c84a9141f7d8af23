"""deploy/: the compose file validates, its configs load, and services on "other hosts" train through a lone router.

The multi-host test stays on loopback: a standalone router (`mac router`) on a free 127.0.0.1 port, and the
replay, the learner and an actor as separate processes that know the router only from --connect, as they would
on other machines.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import zenoh

from common.config import load_config
from common.nets.vae import default_vae_path
from common.wire import bus
from tests.integration.conftest import ROOT, StatsWatch, wait_until, write_config

DEPLOY = ROOT / "deploy"
SERVICES = {"router", "replay", "learner", "evaluator", "actor"}
ROUTER_ENDPOINT = "tls/router:7447"  # what every service in the compose network connects to


# ------------------------------------------------------------------------------------------------ helpers
def _json5(path: Path) -> dict:
    """The deploy/zenoh files are JSON apart from whole-line // comments."""
    lines = [ln for ln in path.read_text().splitlines() if not ln.lstrip().startswith("//")]
    return json.loads("\n".join(lines))


def _compose_tools() -> list[list[str]]:
    tools = []
    if shutil.which("docker-compose"):
        tools.append(["docker-compose"])
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True, timeout=30).returncode == 0:
        tools.append([docker, "compose"])
    return tools


def _compose_env() -> dict:
    # The file's defaults, not whatever the caller's shell sets.
    return {k: v for k, v in os.environ.items()
            if k not in ("ZENOH_IMAGE", "MAC_PUBLISH_ADDR", "MAC_PUBLISH_PORT", "MAC_IMAGE", "MAC_BASE", "MAC_ACTORS",
                         "RUST_LOG")}


def _compose(tool: list[str], files: list[str], *args: str) -> str:
    cmd = tool + [a for f in files for a in ("-f", f)] + ["config", *args]
    out = subprocess.run(cmd, cwd=DEPLOY, capture_output=True, text=True, timeout=60, env=_compose_env())
    assert out.returncode == 0, f"{' '.join(cmd)} rejected the compose file:\n{out.stderr}"
    return out.stdout


def _parsed_config(tool: list[str], files: list[str]) -> dict | None:
    """The resolved compose config as a dict, or None where no YAML reader is at hand."""
    if tool[-1] == "compose":  # the Docker CLI plugin prints JSON itself
        return json.loads(_compose(tool, files, "--format", "json"))
    text = _compose(tool, files)
    try:
        import yaml
    except ImportError:
        yaml = None
    if yaml is not None:
        return yaml.safe_load(text)
    # Debian's docker-compose is a Python program built on PyYAML: read its output with its own interpreter.
    with open(shutil.which(tool[0]), "rb") as fh:
        first = fh.readline()
    if not first.startswith(b"#!"):
        return None
    to_json = "import json, sys, yaml; json.dump(yaml.safe_load(sys.stdin), sys.stdout)"
    reader = first[2:].decode().split() + ["-c", to_json]
    out = subprocess.run(reader, input=text, capture_output=True, text=True, timeout=60)
    return json.loads(out.stdout) if out.returncode == 0 else None


def _mounts(service: dict) -> dict[str, str]:
    """target -> source of a service's volumes, from the short (`src:dst:ro`) or the long form."""
    out = {}
    for v in service.get("volumes", []):
        if isinstance(v, str):
            source, target = v.split(":")[:2]
        else:
            source, target = v.get("source", ""), v["target"]
        out[target] = source
    return out


def _port_open(endpoint: str) -> bool:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.2):
            return True
    except OSError:
        return False


# ----------------------------------------------------------------------------------------- compose file
def _published(port) -> tuple[str, int]:
    """(host address, container port) of one `ports:` entry, short (`ip:host:container/tcp`) or long form."""
    if isinstance(port, dict):
        return port.get("host_ip", ""), int(port["target"])
    parts = str(port).split("/")[0].split(":")
    return (parts[0] if len(parts) == 3 else ""), int(parts[-1])


@pytest.mark.parametrize("files", [["docker-compose.yml"], ["docker-compose.yml", "docker-compose.podman.yml"]],
                         ids=["compose", "podman"])
def test_compose_file_validates_and_wires_a_locked_star(files):
    tools = _compose_tools()
    if not tools:
        pytest.skip("neither Debian's docker-compose nor the `docker compose` plugin is installed "
                    "(apt-get install -y docker-compose; .ci/run installs it)")
    run_config = load_config(DEPLOY / "config" / "mac.toml")
    for tool in tools:
        _compose(tool, files, "-q")
        assert set(_compose(tool, files, "--services").split()) == SERVICES
        cfg = _parsed_config(tool, files)
        if cfg is None:
            pytest.skip(f"{tool[0]} validated the file, but no YAML reader is available to inspect it")
        services = cfg["services"]
        assert set(services) == SERVICES
        for name, svc in services.items():
            assert svc.get("restart") == "unless-stopped", name
            assert Path(svc["build"]["context"]).resolve() == ROOT
            assert (ROOT / svc["build"]["dockerfile"]).is_file()
            assert svc["build"]["args"]["BASE"] == "python:3.11-slim"  # a registry's base unless MAC_BASE says
            assert not svc.get("init"), "tini is the image's PID 1: no second init"
            # Every service gets the certificates read-only and is told which identity is its own.
            assert _mounts(svc).get("/certs-in") == str(DEPLOY / "certs"), name
            assert any(v.endswith(":/certs-in:ro") or (isinstance(v, dict) and v.get("read_only"))
                       for v in svc["volumes"] if "certs-in" in str(v)), f"{name} must mount the certificates :ro"
            assert svc["environment"]["MAC_IDENTITY"] == name, name

        router = services["router"]
        # `mac router` in the project image: mutual TLS as `router`, the access rules next to its certificate.
        assert router["command"][:2] == ["mac", "router"], router["command"]
        assert router["command"][router["command"].index("--listen") + 1] == "tls/0.0.0.0:7447"
        assert router["command"][router["command"].index("--certs") + 1] == run_config.bus.certs
        published = [_published(p) for p in router.get("ports", [])]
        # Published, but on this host's loopback unless MAC_PUBLISH_ADDR opens it.
        assert published == [("127.0.0.1", 7447)], router.get("ports")

        for name in ("replay", "learner", "evaluator"):
            svc = services[name]
            command = svc["command"]
            assert command[:3] == ["python", "-m", f"services.{name}"], command
            assert "--connect" not in command, "services connect to the config's `listen` (tls/router:7447)"
            assert command[command.index("--config") + 1] == "/etc/mac/mac.toml"
            assert "--resume" in command  # restarts continue from the checkpoint / snapshot in the volume
            mounts = _mounts(svc)
            assert mounts.get("/etc/mac") == str(DEPLOY / "config")
            assert run_config.run_dir in mounts, f"{name} must keep {run_config.run_dir} in a volume: {mounts}"
            assert not mounts[run_config.run_dir].startswith("/"), "the run dir is a named volume"

        actor = services["actor"]
        assert "container_name" not in actor and not actor.get("ports"), "a fixed name or port blocks --scale"
        assert actor["entrypoint"][:2] == ["tini", "--"], "PID 1 forwards SIGTERM to the actor"
        assert actor["entrypoint"][-3].endswith("deploy/entrypoint.sh")
        assert actor["entrypoint"][-1].endswith("deploy/actor-entrypoint.sh")
        if "docker-compose.podman.yml" in files:
            assert int(actor["deploy"]["replicas"]) == 2  # podman-compose 1.0.3 ignores --scale
        assert "MAC_CONNECT" not in actor["environment"]
        assert actor["environment"]["MAC_CONFIG"] == "/etc/mac/mac.toml"
        assert _mounts(actor).get("/etc/mac") == str(DEPLOY / "config")
        assert not _mounts(actor).get("/claims", "/").startswith("/"), "the actors' claims are a shared named volume"
        assert {"runs", "claims"} <= set(cfg.get("volumes", {}))


# ------------------------------------------------------------------------------------------------ configs
def test_run_config_and_zenoh_client_config_agree(tmp_path):
    from common.wire.certs import load_identity, make_certs

    config = load_config(DEPLOY / "config" / "mac.toml")
    assert config.listen == ROUTER_ENDPOINT and config.run_dir == "/runs"
    assert config.bus.secure and config.bus.access_control and config.bus.certs == "/run/mac/certs"
    assert config.actor.vae_path == "" and tuple(config.env.depth_shape) == (64, 112)  # the shipped VAE

    client = _json5(DEPLOY / "zenoh" / "client.json5")
    assert client["scouting"]["multicast"]["enabled"] is False
    # Zenoh's own JSON5 reader takes the file as it is, comments and all.
    parsed = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "client.json5"))
    assert json.loads(parsed.get_json("scouting/multicast/enabled")) is False
    assert json.loads(parsed.get_json("mode")) == "client"
    # client.json5 states what common.wire.bus builds in code for a secure operator session (files in certs/).
    make_certs(tmp_path / "certs", 0)
    tls = load_identity(tmp_path / "certs", "operator").tls
    built = bus.zenoh_config(mode="client", connect=["tls/127.0.0.1:7447"], tls=tls)
    for key in ("mode", "connect/endpoints", "scouting/multicast/enabled", "scouting/gossip/enabled",
                "transport/shared_memory/enabled", "transport/link/protocols", "transport/link/tls/enable_mtls",
                "transport/link/tls/verify_name_on_connect"):
        assert json.loads(built.get_json(key)) == json.loads(parsed.get_json(key)), key
    for key in ("root_ca_certificate", "connect_certificate", "connect_private_key", "listen_certificate",
                "listen_private_key"):
        here = Path(json.loads(built.get_json(f"transport/link/tls/{key}"))).relative_to(tmp_path)
        assert json.loads(parsed.get_json(f"transport/link/tls/{key}")) == str(here), key


def _entrypoint(**env) -> subprocess.CompletedProcess:
    full = {"PATH": os.environ["PATH"], "MAC_DRY_RUN": "1", **env}
    return subprocess.run(["sh", str(DEPLOY / "actor-entrypoint.sh")], env=full, capture_output=True, text=True,
                          timeout=30)


def _actor_id(out: subprocess.CompletedProcess) -> str:
    assert out.returncode == 0, out.stderr
    words = out.stdout.split()
    assert words[:3] == ["python", "-m", "services.actor"]
    return words[words.index("--id") + 1]


def test_actor_entrypoint_gives_each_replica_an_integer_id():
    hosts = [f"{i:012x}" for i in range(0x3F2A9C1B7E00, 0x3F2A9C1B7E00 + 16)]  # container ids look like this
    ids = [_actor_id(_entrypoint(HOSTNAME=h)) for h in hosts]
    assert all(re.fullmatch(r"\d{1,6}", i) for i in ids), ids
    assert len(set(ids)) == len(ids), "replicas must not share an id"
    assert _actor_id(_entrypoint(HOSTNAME=hosts[0])) == ids[0], "a restarted container keeps its id"
    assert _actor_id(_entrypoint(HOSTNAME=hosts[0], ACTOR_ID="7")) == "7"
    assert _actor_id(_entrypoint(ACTOR_ID="007")) == "7"
    words = _entrypoint(ACTOR_ID="3", MAC_CONNECT="tls/10.0.0.5:7447").stdout.split()
    assert words[words.index("--connect") + 1] == "tls/10.0.0.5:7447"
    assert "--connect" not in _entrypoint(ACTOR_ID="3").stdout.split(), "default: the config's listen"
    for bad in ("x7", "-1", "1000000"):
        out = _entrypoint(ACTOR_ID=bad)
        assert out.returncode == 2 and "ACTOR_ID" in out.stderr, (bad, out)


# ------------------------------------------------------------------------ the image's root entry point
CLAIMANT = "echo id=$ACTOR_ID; ls \"$MAC_CERTS_DIR\"; " \
           "cat \"$MAC_CERTS_IN/ca.key\" >/dev/null 2>&1 && echo CA-KEY-READ; " \
           "cat \"$MAC_CERTS_DIR/actor-$ACTOR_ID.key\" >/dev/null && echo own-key-read; exec sleep 60"


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv") or not shutil.which("flock"),
                    reason="deploy/entrypoint.sh drops root with setpriv and claims with flock: run as root")
def test_entrypoint_hands_each_actor_one_free_identity_and_drops_root():
    from common.wire.certs import make_certs

    tmp_path = Path(tempfile.mkdtemp(prefix="mac-entrypoint-"))  # pytest's tmp_path is 0700: nobody cannot enter
    tmp_path.chmod(0o755)
    certs = tmp_path / "certs"
    make_certs(certs, 2, run="compose")
    procs: list[subprocess.Popen] = []

    def start(n: int, **env) -> subprocess.Popen:
        full = {"PATH": os.environ["PATH"], "MAC_IDENTITY": "actor", "MAC_CERTS_IN": str(certs),
                "MAC_CERTS_DIR": str(tmp_path / f"held-{n}"), "MAC_CLAIMS": str(tmp_path / "claims"),
                "MAC_USER": "nobody", **env}
        p = subprocess.Popen(["sh", str(DEPLOY / "entrypoint.sh"), "sh", "-c", CLAIMANT], env=full,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(p)
        return p

    def first_lines(p: subprocess.Popen, n: int) -> list[str]:
        return [p.stdout.readline().strip() for _ in range(n)]

    try:
        a, b = start(0), None
        assert first_lines(a, 5) == ["id=0", "actor-0.key", "actor-0.pem", "ca.pem", "own-key-read"]
        b = start(1)
        assert first_lines(b, 5) == ["id=1", "actor-1.key", "actor-1.pem", "ca.pem", "own-key-read"]
        # No third identity: a clear refusal, not a shared one.
        c = start(2)
        assert c.wait(timeout=30) == 2 and "in use" in c.stderr.read()
        # A pinned id that a live actor holds is refused too.
        d = start(3, ACTOR_ID="1")
        assert d.wait(timeout=30) == 2 and "actor-1 is in use" in d.stderr.read()
        # kill -9 frees the identity at once: a restarted container takes it again.
        a.kill()
        a.wait(timeout=30)
        e = start(4)
        assert first_lines(e, 1) == ["id=0"]
        held = tmp_path / "held-4"
        assert (held / "actor-0.key").stat().st_uid == 65534 and (held / "actor-0.key").stat().st_mode & 0o077 == 0
        assert sorted(os.listdir(held)) == ["actor-0.key", "actor-0.pem", "ca.pem"], "its own identity only"
        # The router gets its pair and the access rules; an unknown identity is a clear error.
        r = subprocess.run(["sh", str(DEPLOY / "entrypoint.sh"), "ls", str(tmp_path / "held-r")],
                           env={"PATH": os.environ["PATH"], "MAC_IDENTITY": "router", "MAC_CERTS_IN": str(certs),
                                "MAC_CERTS_DIR": str(tmp_path / "held-r"), "MAC_USER": "nobody"},
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0 and r.stdout.split() == ["acl.json", "ca.pem", "router.key", "router.pem"], r
        r = subprocess.run(["sh", str(DEPLOY / "entrypoint.sh"), "true"],
                           env={"PATH": os.environ["PATH"], "MAC_IDENTITY": "nobody-known", "MAC_CERTS_IN": str(certs),
                                "MAC_CERTS_DIR": str(tmp_path / "held-x"), "MAC_USER": "nobody"},
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and "nobody-known.pem is missing" in r.stderr
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
        shutil.rmtree(tmp_path)


# ------------------------------------------------------------------------------------ services elsewhere
@pytest.mark.slow
def test_services_on_other_hosts_train_through_a_standalone_router(tmp_path, endpoint, services):
    run = "deploy"
    assert default_vae_path().exists(), f"the shipped VAE {default_vae_path()} is missing: actors cannot start"
    # The config's own `listen` leads nowhere: as on another host, each process learns the router from --connect.
    # The actor uses the shipped VAE (no vae_path), as a deployed actor does.
    config = write_config(tmp_path, bus.free_tcp_endpoint(), run=run, actor={"vae_path": ""})
    with open(tmp_path / "router.log", "ab") as log:
        router = subprocess.Popen([sys.executable, "-m", "mac.cli", "router", "--listen", endpoint],
                                  cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    services.procs.append(router)  # killed at teardown if the test fails half-way
    wait_until(lambda: router.poll() is not None or _port_open(endpoint), 30, "the router to listen")
    assert router.poll() is None, (tmp_path / "router.log").read_text()

    replay = services.start("replay", config, endpoint)
    learner = services.start("learner", config, endpoint)
    actor = services.start("actor", config, endpoint, sid="7")

    with bus.open_session(mode="client", connect=[endpoint]) as session:
        watch = StatsWatch(session, run)
        try:
            watch.wait(lambda w: w.get("actor", "7")["env_steps"] > 0 and w.get("replay")["size"] > 0
                       and w.get("learner")["updates"] > 0, 90, "actor steps, replay inserts and learner updates")
        except AssertionError:
            for p, name, sid in ((replay, "replay", "0"), (learner, "learner", "0"), (actor, "actor", "7")):
                if p.poll() is not None:
                    raise AssertionError(
                        f"{name} exited with {p.returncode}:\n{services.log(name, sid)[-3000:]}") from None
            raise

    out = subprocess.run([sys.executable, "-m", "mac.cli", "status", "--connect", endpoint, "--run", run, "--json",
                          "--once"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    summary = json.loads([ln for ln in out.stdout.splitlines() if ln.startswith("{")][-1])
    assert [a["id"] for a in summary["actors"]] == ["7"]
    assert summary["actors"][0]["env_steps"] > 0
    assert summary["replay"]["size"] > 0 and summary["learner"]["updates"] > 0
    assert {"actor/7", "replay/0", "learner/0"} <= set(summary["alive"])

    # Stop as `docker compose stop` does (reverse dependency order): every process exits cleanly.
    for p in (actor, learner, replay, router):
        assert services.stop(p) == 0
    # What --resume reads after a restart.
    assert (tmp_path / "runs" / run / "learner" / "checkpoint.pt").exists()
    assert (tmp_path / "runs" / run / "replay" / "replay.npz").exists()
