#!/usr/bin/env bash
# `make compose-test`: the compose stack for real, on Podman (no Docker engine or registry needed).
#
#  1. installs podman, runc, podman-compose and debootstrap with apt when missing (run as root); runc always, as
#     podman's runtime (deploy/podman/env.sh): the crun podman falls back to refuses cgroups v1 / hybrid hosts;
#  2. builds the local base localhost/mac-base:bookworm from Debian packages once (deploy/build-base.sh; skipped
#     when it exists) and the project image on top (skipped when its inputs are unchanged; else the layer cache);
#  3. makes the stack's certificates (`mac certs`), brings it up on its locked bus (`mac router` with mutual TLS and
#     access control, replay, learner, MAC_ACTORS=2 actors) with the router published on a free 127.0.0.1 port,
#     and waits until `mac status` (from this host, over that port, as the operator) shows every service moving;
#     checks that the actors took ids 0..N-1 from the certificates, that each container holds only its own key and
#     runs its service as user mac, that plain TCP is refused and that an actor's certificate cannot stop or steer
#     the run (`compose_check.py locked`);
#  4. stops it (`podman-compose stop`: SIGTERM through tini -> final checkpoint and replay snapshot in the volume),
#     checks the exit codes and the files, starts it again and checks that the learner resumed its update count;
#  5. removes every container, network and volume it made, also on failure (images stay, as the build cache).
#
# `deploy/compose-test.sh --can-run` only answers whether podman can run a container here, with the runtime the test
# uses (installing podman and runc when missing and possible): exit 0, or exit 1 with the reason on stderr. .ci/run
# and tests/integration/test_compose.py use it to skip plainly.
#
# Environment: MAC_COMPOSE_TOOL (podman-compose, or docker-compose: Debian's docker-compose 1.29 talking to a
# `podman system service` socket this script starts and stops), MAC_ACTORS (2), MAC_BASE
# (localhost/mac-base:bookworm; python:3.11-slim where a registry is reachable), MAC_IMAGE (localhost/mac-squeeze:compose-test), MAC_COMPOSE_PROJECT (mac-compose-test),
# MAC_COMPOSE_TIMEOUT (seconds to wait for the stack to move, 300), MAC_COMPOSE_MEASURE=SECONDS: also measure env
# steps/s and updates/s of the stack, then of `mac up --actors MAC_ACTORS` with the same config and window.
set -euo pipefail
cd "$(dirname "$0")/.."
START=$SECONDS

ACTORS=${MAC_ACTORS:-2}
MAC_BASE=${MAC_BASE:-localhost/mac-base:bookworm}
IMAGE=${MAC_IMAGE:-localhost/mac-squeeze:compose-test}
PROJECT=${MAC_COMPOSE_PROJECT:-mac-compose-test}
TIMEOUT=${MAC_COMPOSE_TIMEOUT:-300}
MEASURE=${MAC_COMPOSE_MEASURE:-0}
RUN=compose  # `run` in deploy/config/mac.toml
VENV=${VENV:-.venv}
PY=$VENV/bin/python
LOGS=$(mktemp -d /tmp/mac-compose-test.XXXXXX)  # build, up, stop logs and status JSON; kept when the test fails
TOOL=${MAC_COMPOSE_TOOL:-podman-compose}
case "$TOOL" in
    podman-compose) FILES=(-f docker-compose.yml -f docker-compose.podman.yml) ;;
    docker-compose) FILES=(-f docker-compose.yml) ;;
    *) echo "compose-test: MAC_COMPOSE_TOOL must be podman-compose or docker-compose, not '$TOOL'" >&2; exit 2 ;;
esac

log() { printf 'compose-test [%4ds]: %s\n' "$((SECONDS - START))" "$*" >&2; }
die() { log "FAILED: $*"; exit 1; }

# ------------------------------------------------------------------------------------------- 1. the tools
apt_install() {
    [ "$(id -u)" = 0 ] || { log "needs $* (apt-get install -y $*, as root)"; return 1; }
    command -v apt-get >/dev/null || { log "needs $* and there is no apt-get here"; return 1; }
    log "installing $*"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}

need_runtime() {  # podman and runc (always runc: see deploy/podman/env.sh), installed where missing
    local need=()
    command -v podman >/dev/null || need+=(podman)
    command -v runc >/dev/null || need+=(runc)
    [ ${#need[@]} -eq 0 ] || apt_install "${need[@]}"
}

can_run() {  # podman runs a container: a rootfs of /usr/bin/true and its libraries, no image or registry needed
    need_runtime || return 1
    [ "$(id -u)" = 0 ] || { log "rootless podman is not set up by this script: run it as root"; return 1; }
    . deploy/podman/env.sh
    local dir f out
    dir=$(mktemp -d /tmp/mac-podman-probe.XXXXXX)
    for f in /usr/bin/true $(ldd /usr/bin/true | grep -o '/[^ ]*'); do
        mkdir -p "$dir$(dirname "$f")" && cp -L "$f" "$dir$f"
    done
    out=$(podman run --rm --network none --rootfs "$dir" /usr/bin/true 2>&1) || {
        rm -rf "$dir"; log "podman cannot run a container here: ${out:0:300}"; return 1; }
    rm -rf "$dir"
}
if [ "${1:-}" = "--can-run" ]; then
    can_run || exit 1
    log "podman can run containers here"
    exit 0
fi

[ -x "$PY" ] || die "$PY is missing: run make test (or make .venv/.installed-test) first"
need_runtime || die "cannot install podman and runc"
missing=()
command -v "$TOOL" >/dev/null || missing+=("$TOOL")
if [[ $MAC_BASE == localhost/mac-base:* ]] && ! command -v debootstrap >/dev/null; then missing+=(debootstrap); fi
if [ ${#missing[@]} -gt 0 ]; then apt_install "${missing[@]}" || die "cannot install ${missing[*]}"; fi
. deploy/podman/env.sh  # runc with explicit rlimits where the host needs it (deploy/podman/containers.conf)
log "podman $(podman version --format '{{.Client.Version}}'), $TOOL, CONTAINERS_CONF=${CONTAINERS_CONF:-}"

CERTS=$LOGS/certs  # this test's own CA and identities (mac certs), mounted read-only into every container
compose() { (cd deploy && MAC_IMAGE=$IMAGE MAC_BASE=$MAC_BASE MAC_ACTORS=$ACTORS MAC_PUBLISH_ADDR=127.0.0.1 \
    MAC_PUBLISH_PORT=$PORT MAC_CERTS=$CERTS "$TOOL" -p "$PROJECT" "${FILES[@]}" "$@"); }

# Both tools label their containers with the project (podman-compose adds Docker's label too).
containers() { podman ps -a --format '{{.Names}}' --filter "label=com.docker.compose.project=$PROJECT"; }

cleanup() {
    local rc=$?
    set +e
    if [ $rc -ne 0 ] && [ -n "$(containers)" ]; then
        for c in $(containers); do
            echo "----- podman logs --tail 40 $c" >&2
            podman logs --tail 40 "$c" >&2
        done
    fi
    log "removing the containers, network and volume of project $PROJECT"
    for c in $(containers); do podman rm -f -t 0 "$c" >/dev/null; done
    podman volume rm -f "${PROJECT}_runs" "${PROJECT}_claims" >/dev/null 2>&1
    podman network rm -f "${PROJECT}_default" >/dev/null 2>&1
    [ -n "$(containers)" ] && log "WARNING: containers left: $(containers)"
    [ -n "$SERVICE_PID" ] && kill "$SERVICE_PID" 2>/dev/null && wait "$SERVICE_PID" 2>/dev/null
    if [ $rc -eq 0 ]; then
        rm -rf "$LOGS"
        log "PASSED in $((SECONDS - START)) s"
    else
        log "FAILED (exit $rc); logs in $LOGS"
    fi
    exit $rc
}
PORT=0
SERVICE_PID=
# A stack left over by an interrupted run would hold the names: clear it first.
for c in $(containers); do podman rm -f -t 0 "$c" >/dev/null || true; done
podman volume rm -f "${PROJECT}_runs" "${PROJECT}_claims" >/dev/null 2>&1 || true
trap cleanup EXIT
trap 'exit 130' INT TERM
if [ "$TOOL" = docker-compose ]; then
    # Docker's API on a unix socket (nothing listens on the network), for this script's lifetime only.
    export DOCKER_HOST=unix://$LOGS/podman.sock
    podman system service --time=0 "$DOCKER_HOST" >"$LOGS/podman-service.log" 2>&1 &
    SERVICE_PID=$!
    for _ in $(seq 50); do [ -S "$LOGS/podman.sock" ] && break; sleep 0.2; done
    [ -S "$LOGS/podman.sock" ] || die "podman system service did not start"
fi


# ------------------------------------------------------------------------------------------- 2. the images
if [[ $MAC_BASE == localhost/mac-base:* ]]; then
    MAC_BASE=$MAC_BASE deploy/build-base.sh
fi
# The build stage takes torch 2.13.0 (CPU) from pip's find-links folder on this host, and the CA bundle pip
# trusts here (for a TLS-inspecting egress proxy): deploy/local/README.md. Nothing of it reaches the final image.
mkdir -p deploy/local
if ! ls deploy/local/torch-2.13.0*.whl >/dev/null 2>&1; then
    for dir in ${PIP_FIND_LINKS:-} $("$VENV/bin/pip" config list 2>/dev/null | sed -n "s/^[^=]*find-links='\(.*\)'$/\1/p"); do
        dir=${dir#file://}
        wheel=$(ls "$dir"/torch-2.13.0*cp311*linux*x86_64.whl 2>/dev/null | head -n 1) || true
        if [ -n "$wheel" ]; then
            ln -f "$wheel" deploy/local/ 2>/dev/null || cp "$wheel" deploy/local/
            log "torch wheel for the build: $wheel"
            break
        fi
    done
fi
ca=${PIP_CERT:-$("$VENV/bin/pip" config get global.cert 2>/dev/null || true)}
if [ -n "$ca" ] && [ -f "$ca" ] && ! cmp -s "$ca" deploy/local/ca-certificates.crt; then
    cp "$ca" deploy/local/ca-certificates.crt
    log "CA bundle for pip in the build: $ca"
fi
# The build's inputs in one digest (sources as they are on disk, the base image's id, the wheel's name, size and
# time): an image labelled with it is current, and the build (half a minute even when every layer is cached, as
# podman hashes the 1.4 GB venv it copies) is skipped.
inputs=$( { podman image inspect --format '{{.Id}}' "$MAC_BASE"; echo "$MAC_BASE"
            find pyproject.toml README.md common services mac benchmarks models deploy/Dockerfile deploy/Dockerfile.dockerignore \
                 deploy/entrypoint.sh deploy/actor-entrypoint.sh deploy/config deploy/zenoh deploy/local/ca-certificates.crt \
                 -type f -not -name '*.pyc' -not -path '*/__pycache__/*' 2>/dev/null | LC_ALL=C sort | xargs sha256sum
            stat -c '%n %s %Y' deploy/local/*.whl 2>/dev/null; } | sha256sum | cut -c 1-16)
if [ "$(podman image inspect --format '{{index .Labels "mac.build-inputs"}}' "$IMAGE" 2>/dev/null)" = "$inputs" ]; then
    log "$IMAGE is current (build inputs $inputs): no build"
else
    t=$SECONDS
    log "building $IMAGE on $MAC_BASE"
    podman build --network host -f deploy/Dockerfile --ignorefile deploy/Dockerfile.dockerignore \
        --build-arg "BASE=$MAC_BASE" --label "mac.build-inputs=$inputs" -t "$IMAGE" . >$LOGS/build.log 2>&1 \
        || { tail -40 $LOGS/build.log >&2; die "image build failed (log: $LOGS/build.log)"; }
    log "image built in $((SECONDS - t)) s"
fi

# ------------------------------------------------------------------------------------------- 3. up, moving
PORT=$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
ENDPOINT=tls/127.0.0.1:$PORT
"$PY" -m mac.cli certs --out "$CERTS" --actors "$ACTORS" --run "$RUN" --host router >$LOGS/certs.log 2>&1 \
    || { cat $LOGS/certs.log >&2; die "mac certs"; }
log "up: router, replay, learner, $ACTORS actors on mutual TLS; router published on 127.0.0.1:$PORT"
if [ "$TOOL" = docker-compose ]; then up_args=(--scale "actor=$ACTORS"); else up_args=(); fi
compose up -d --no-build "${up_args[@]}" >$LOGS/up.log 2>&1 || { cat $LOGS/up.log >&2; die "podman-compose up"; }
t=$SECONDS
"$PY" deploy/compose_check.py wait --connect "$ENDPOINT" --run "$RUN" --actors "$ACTORS" --timeout "$TIMEOUT" \
    --certs "$CERTS" >$LOGS/status.json || die "the stack did not move"
log "every service moving after $((SECONDS - t)) s: $(head -c 400 $LOGS/status.json)"
n_actors=$(podman ps --format '{{.Names}}' --filter "label=com.docker.compose.project=$PROJECT" \
    --filter "label=com.docker.compose.service=actor" | wc -l)
[ "$n_actors" = "$ACTORS" ] || die "$n_actors actor containers running, expected $ACTORS"
ids=$("$PY" -c 'import json, sys; print(",".join(sorted(a["id"] for a in json.load(open(sys.argv[1]))["actors"])))' \
    $LOGS/status.json)
want=$(seq -s, 0 $((ACTORS - 1)))
[ "$ids" = "$want" ] || die "actor ids $ids: expected one per certificate, $want"
for c in $(podman ps --format '{{.Names}}' --filter "label=com.docker.compose.project=$PROJECT"); do
    held=$(podman exec "$c" ls /run/mac/certs | tr '\n' ' ')
    case "$(echo $held | wc -w)" in 3|4) ;; *) die "$c holds $held in /run/mac/certs: expected its own identity only" ;; esac
    users=$(podman top "$c" user comm | awk 'NR > 1 && $2 ~ /python|mac/ {print $1}' | sort -u | tr '\n' ' ')
    [ "$users" = "mac " ] || die "$c runs its service as '$users', expected mac"
done
log "actor ids $ids, one per certificate; each container holds its own identity and runs as mac"
started() { for c in $(containers); do podman inspect --format '{{.Name}} {{.State.StartedAt}}' "$c"; done; }
started >$LOGS/started-before
"$PY" deploy/compose_check.py locked --connect "$ENDPOINT" --run "$RUN" --certs "$CERTS" --actor-id 0 \
    >$LOGS/locked.json || die "the bus is not locked"
started | cmp -s - $LOGS/started-before || die "a container restarted after the actor's puts on control/weights"
log "bus locked: $(cat $LOGS/locked.json)"

if [ "$MEASURE" != 0 ]; then
    sleep 20  # past the start-up transient, as for mac up below
    "$PY" deploy/compose_check.py rates --connect "$ENDPOINT" --run "$RUN" --window "$MEASURE" \
        --certs "$CERTS" >$LOGS/rates.json || die "measuring the stack"
    log "compose rates: $(cat $LOGS/rates.json)"
fi

# ------------------------------------------------------------------------------------------- 4. stop, resume
# docker-compose gives each service its stop_grace_period; podman-compose 1.0.3 ignores it: 60 s for all.
if [ "$TOOL" = docker-compose ]; then stop_args=(); else stop_args=(-t 60); fi
log "stop (SIGTERM through tini, then the grace period)"
compose stop "${stop_args[@]}" >$LOGS/stop.log 2>&1 || { cat $LOGS/stop.log >&2; die "podman-compose stop"; }
for c in $(containers); do
    state=$(podman inspect --format '{{.State.Status}} {{.State.ExitCode}}' "$c")
    [ "$state" = "exited 0" ] || die "$c after stop: $state (expected a clean exit 0)"
done
learner=${PROJECT}_learner_1
replay=${PROJECT}_replay_1
before=$(podman logs "$learner" 2>&1 | sed -n 's/.*learner checkpoint: \([0-9]*\) updates.*/\1/p' | tail -n 1)
[ -n "$before" ] || die "no final checkpoint in the learner's log"
snap=$(podman logs "$replay" 2>&1 | grep 'replay snapshot:' | tail -n 1)
[ -n "$snap" ] || die "no final snapshot in the replay's log"
podman run --rm -v "${PROJECT}_runs:/runs:ro" --entrypoint ls "$IMAGE" \
    "/runs/$RUN/learner/checkpoint.pt" "/runs/$RUN/replay/replay.npz" >/dev/null \
    || die "checkpoint or snapshot missing from the volume ${PROJECT}_runs"
log "stopped cleanly: final checkpoint at $before updates; ${snap#*replay snapshot: }"

log "start again"
compose start >$LOGS/start.log 2>&1 || { cat $LOGS/start.log >&2; die "podman-compose start"; }
t=$SECONDS
"$PY" deploy/compose_check.py wait --connect "$ENDPOINT" --run "$RUN" --actors "$ACTORS" --timeout "$TIMEOUT" \
    --min-updates "$before" --certs "$CERTS" >$LOGS/status.json || die "the restarted stack did not resume and move"
after=$("$PY" -c 'import json, sys; s = json.load(open(sys.argv[1])); print(s["learner"]["updates"])' \
    $LOGS/status.json)
resumed=$(podman logs "$learner" 2>&1 | grep 'learner resumed from' | tail -n 1)
[ -n "$resumed" ] || die "the learner's log does not say it resumed"
[ "$after" -ge "$before" ] || die "learner updates after restart ($after) < before the stop ($before)"
log "resumed after $((SECONDS - t)) s: ${resumed#*learner }; now $after updates (>= $before)"

if [ "$MEASURE" != 0 ]; then
    compose stop "${stop_args[@]}" >/dev/null 2>&1 || true
    log "measuring mac up --actors $ACTORS (same config, 20 s warm-up, $MEASURE s window)"
    "$PY" deploy/compose_check.py mac-up --config deploy/config/mac.toml --actors "$ACTORS" --warmup 20 \
        --window "$MEASURE" >$LOGS/mac-up-rates.json || die "measuring mac up"
    log "mac up rates: $(cat $LOGS/mac-up-rates.json)"
    "$PY" - $LOGS/rates.json $LOGS/mac-up-rates.json <<'EOF'
import json, sys
c, m = (json.load(open(p)) for p in sys.argv[1:3])
for k in ("env_steps_per_s", "updates_per_s"):
    print(f"compose/mac up {k}: {c[k]} / {m[k]} = {c[k] / m[k]:.2f}" if m[k] else f"{k}: mac up gave 0")
EOF
fi
