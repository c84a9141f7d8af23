# Override for podman-compose 1.0.3 (Debian 12), which reads `deploy.replicas` but ignores `--scale`:
# MAC_ACTORS actors (default 2, at most as many as actor certificates):
#   podman-compose -f docker-compose.yml -f docker-compose.podman.yml up -d
# podman-compose also ignores stop_grace_period: stop with `podman-compose stop -t 60` (deploy/README.md).
services:
  actor:
    deploy:
      replicas: ${MAC_ACTORS:-2}
