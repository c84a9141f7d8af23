#!/bin/sh
# Entry point of an actor container: one MAC actor with an id of its own, so that
# `docker compose up --scale actor=N` gives N actors that never share stats, liveliness or transition keys.
#
# The actor uses its id as an integer index (seeds, episode ids), so the id is a non-negative integer:
#   ACTOR_ID set     -> that id (pin ids by hand, e.g. one per host or per compose file)
#   otherwise        -> CRC-32 of the container hostname (the container id in compose) mod 10^6:
#                       stable across restarts of the same container, distinct between replicas
#                       (two of N replicas collide with odds about N^2 / 2 000 000).
# On the compose stack's locked bus deploy/entrypoint.sh has set ACTOR_ID already: the id of the actor
# certificate this container claimed.
# MAC_CONFIG (default /etc/mac/mac.toml) picks the run config; MAC_CONNECT, when set, the router (default: the
# config's `listen`); extra arguments go to the actor. MAC_DRY_RUN=1 prints the command instead of running it.
set -eu

if [ -n "${ACTOR_ID:-}" ]; then
    id=$ACTOR_ID
else
    host=${HOSTNAME:-$(cat /etc/hostname)}
    crc=$(printf '%s' "$host" | cksum | cut -d ' ' -f 1)
    id=$((crc % 1000000))
fi
case "$id" in
    '' | *[!0-9]*)
        echo "actor-entrypoint: ACTOR_ID must be a non-negative integer, got '$id'" >&2
        exit 2
        ;;
esac
while case "$id" in 0?*) true ;; *) false ;; esac; do id=${id#0}; done  # "007" -> "7": one spelling per id
if [ "${#id}" -gt 6 ]; then
    echo "actor-entrypoint: ACTOR_ID must be below 1000000, got '$id'" >&2
    exit 2
fi

if [ -n "${MAC_CONNECT:-}" ]; then
    set -- --connect "$MAC_CONNECT" "$@"
fi
set -- python -m services.actor --config "${MAC_CONFIG:-/etc/mac/mac.toml}" --id "$id" "$@"
if [ "${MAC_DRY_RUN:-0}" = 1 ]; then
    echo "$@"
    exit 0
fi
echo "actor-entrypoint: actor id $id (host ${HOSTNAME:-?})" >&2
exec "$@"
