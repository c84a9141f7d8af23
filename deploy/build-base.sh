#!/usr/bin/env bash
# Build a local base image for deploy/Dockerfile from Debian packages alone, for hosts that reach no container
# registry (FROM python:3.11-slim cannot be pulled) but do reach a Debian mirror:
#
#   debootstrap --variant=minbase bookworm -> import as localhost/debian:bookworm  (the bare root file system)
#   deploy/Dockerfile.base on top          -> localhost/mac-base:bookworm           (python3.11 + venv, EGL/Mesa, tini)
#
# then:  podman build -f deploy/Dockerfile --build-arg BASE=localhost/mac-base:bookworm -t mac-squeeze .
#
# Usage: deploy/build-base.sh [--force]       (run as root: debootstrap and rootful podman need it)
# Skips every step whose image already exists, unless --force. Environment:
#   ENGINE        podman (default) or docker
#   MAC_BASE      the image to build (default localhost/mac-base:bookworm)
#   DEBIAN_RAW    the imported root file system (default localhost/debian:bookworm)
#   DEBIAN_MIRROR the mirror for debootstrap (default: the first bookworm mirror apt uses on this host)
set -euo pipefail
cd "$(dirname "$0")/.."

ENGINE=${ENGINE:-podman}
MAC_BASE=${MAC_BASE:-localhost/mac-base:bookworm}
DEBIAN_RAW=${DEBIAN_RAW:-localhost/debian:bookworm}
FORCE=0
[ "${1:-}" = "--force" ] && FORCE=1

log() { echo "build-base: $*" >&2; }

image_exists() {
    if [ "$ENGINE" = podman ]; then podman image exists "$1"; else docker image inspect "$1" >/dev/null 2>&1; fi
}

# runc with explicit rlimits (see deploy/podman/containers.conf), unless CONTAINERS_CONF says otherwise.
[ "$ENGINE" = podman ] && . deploy/podman/env.sh

debian_mirror() {
    if [ -n "${DEBIAN_MIRROR:-}" ]; then echo "$DEBIAN_MIRROR"; return; fi
    local f uri
    # deb822 sources (Debian 12's default): the URIs of a stanza whose suites include bookworm.
    for f in /etc/apt/sources.list.d/*.sources; do
        [ -f "$f" ] || continue
        uri=$(awk 'BEGIN{RS=""} /Suites:[^\n]*bookworm([ \n]|$)/ && !/debian-security/ {
                  if (match($0, /URIs:[ \t]*[^ \t\n]+/)) { s = substr($0, RSTART, RLENGTH); sub(/URIs:[ \t]*/, "", s);
                  print s; exit } }' "$f")
        if [ -n "$uri" ]; then echo "$uri"; return; fi
    done
    # one-line sources: deb [opts] URI bookworm main
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
        [ -f "$f" ] || continue
        uri=$(awk '$1 == "deb" { for (i = 2; i <= NF; i++) if ($i ~ /^[a-z]+:\/\//) { if ($(i+1) == "bookworm") {
                  print $i; exit } } }' "$f")
        if [ -n "$uri" ]; then echo "$uri"; return; fi
    done
    echo "http://deb.debian.org/debian"
}

if image_exists "$MAC_BASE" && [ "$FORCE" = 0 ]; then
    log "$MAC_BASE exists; nothing to do (--force rebuilds it)"
    exit 0
fi

if ! image_exists "$DEBIAN_RAW" || [ "$FORCE" = 1 ]; then
    command -v debootstrap >/dev/null || { log "debootstrap is missing: apt-get install -y debootstrap"; exit 1; }
    mirror=$(debian_mirror)
    root=$(mktemp -d /var/tmp/mac-debootstrap.XXXXXX)
    trap 'rm -rf "$root"' EXIT
    log "debootstrap --variant=minbase bookworm from $mirror"
    start=$SECONDS
    debootstrap --variant=minbase bookworm "$root" "$mirror" >"$root.log" 2>&1 \
        || { tail -20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
    rm -f "$root.log"
    # The image's apt uses the same mirror; drop the host's resolv.conf and apt caches from the image.
    echo "deb $mirror bookworm main" >"$root/etc/apt/sources.list"
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root/etc/resolv.conf"
    log "debootstrap took $((SECONDS - start)) s; importing as $DEBIAN_RAW"
    tar -C "$root" -c . | "$ENGINE" import - "$DEBIAN_RAW" >/dev/null
    rm -rf "$root"
    trap - EXIT
fi

log "building $MAC_BASE from $DEBIAN_RAW (python3, venv, EGL/Mesa, tini)"
build_args=(-f deploy/Dockerfile.base --build-arg "DEBIAN=$DEBIAN_RAW" -t "$MAC_BASE")
build_log=$(mktemp /tmp/mac-build-base.XXXXXX.log)
# apt reaches the mirror through the host's network.
if ! "$ENGINE" build --network host "${build_args[@]}" deploy >"$build_log" 2>&1; then
    tail -30 "$build_log" >&2
    log "FAILED: $ENGINE build of $MAC_BASE (log: $build_log)"
    exit 1
fi
rm -f "$build_log"
log "done: $MAC_BASE"
