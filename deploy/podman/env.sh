# Sourced by deploy/build-base.sh and deploy/compose-test.sh: point podman at deploy/podman/containers.conf
# (runc with explicit rlimits) unless the caller chose a CONTAINERS_CONF. deploy/compose-test.sh installs runc
# first: without it podman falls back to crun, which refuses hosts with cgroups v1 / hybrid ("cgroups in hybrid
# mode not supported, drop all controllers from cgroupv2") and fails the first RUN step of the base image build.
if [ -z "${CONTAINERS_CONF:-}" ]; then
    if command -v runc >/dev/null 2>&1; then
        CONTAINERS_CONF="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/containers.conf"
        export CONTAINERS_CONF
    else
        echo "deploy/podman/env.sh: runc is not installed, so podman uses its default runtime (crun), which fails" \
             "on cgroups v1 / hybrid hosts; apt-get install runc" >&2
    fi
fi
