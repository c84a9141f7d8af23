# Sourced by deploy/build-base.sh and deploy/compose-test.sh: point podman at deploy/podman/containers.conf
# (runc with explicit rlimits) unless the caller chose a CONTAINERS_CONF, or runc is not installed.
if [ -z "${CONTAINERS_CONF:-}" ] && command -v runc >/dev/null 2>&1; then
    CONTAINERS_CONF="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/containers.conf"
    export CONTAINERS_CONF
fi
