# MAC on one Docker (or Podman) host: a Zenoh router, the replay, the learner and N actors (a star: every service
# is a Zenoh client of the router). From this folder:
#
#   docker compose up -d --build --scale actor=4      # or Debian's docker-compose 1.29, same arguments
#   docker compose exec learner mac status --connect tcp/router:7447 --run compose --once
#   docker compose stop                                # actors, then learner (checkpoint), then replay (snapshot)
#
# Podman (podman-compose) and hosts without a registry: deploy/README.md. Services always start with --resume:
# after a restart or `up` again, the learner continues from its checkpoint and the replay from its snapshot, both
# in the `runs` volume. The router's port is published on 127.0.0.1 only unless MAC_PUBLISH_ADDR opens it (actors
# on other hosts: deploy/README.md). Run settings: config/mac.toml; router settings: zenoh/router.json5.

x-mac-service: &mac-service
  image: ${MAC_IMAGE:-mac-squeeze:latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    args:
      # python:3.11-slim from a registry, or the Debian-built localhost/mac-base:bookworm (deploy/build-base.sh).
      BASE: ${MAC_BASE:-python:3.11-slim}
  # No `init: true`: the image's entrypoint is tini, PID 1, which forwards SIGTERM to the service.
  restart: unless-stopped
  environment:
    MUJOCO_GL: egl
    OMP_NUM_THREADS: "1"

services:
  router:
    image: ${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}  # the zenohd matching eclipse-zenoh 1.10 of the services
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    environment:
      RUST_LOG: ${RUST_LOG:-info}
    volumes:
      - ./zenoh:/etc/zenoh:ro
    ports:
      # On this host's loopback only. For actors on other hosts open it on one interface explicitly, e.g.
      # MAC_PUBLISH_ADDR=10.0.0.5 (or 0.0.0.0 for all); MAC_PUBLISH_PORT picks the host port.
      - "${MAC_PUBLISH_ADDR:-127.0.0.1}:${MAC_PUBLISH_PORT:-7447}:7447/tcp"

  replay:
    <<: *mac-service
    command: ["python", "-m", "services.replay", "--config", "/etc/mac/mac.toml",
              "--connect", "tcp/router:7447", "--id", "0", "--resume"]
    depends_on: [router]
    stop_grace_period: 180s  # the final snapshot of a full 500 000-transition buffer takes a while
    volumes:
      - ./config:/etc/mac:ro
      - runs:/runs

  learner:
    <<: *mac-service
    command: ["python", "-m", "services.learner", "--config", "/etc/mac/mac.toml",
              "--connect", "tcp/router:7447", "--id", "0", "--resume"]
    depends_on: [router, replay]
    stop_grace_period: 60s
    volumes:
      - ./config:/etc/mac:ro
      - runs:/runs

  actor:
    # No container_name and no published port: `--scale actor=N` starts N of these, each with its own id.
    <<: *mac-service
    # Setting the entrypoint drops the image's CMD: extra actor arguments go in `command:`.
    entrypoint: ["tini", "--", "sh", "/opt/mac/deploy/actor-entrypoint.sh"]
    environment:
      MUJOCO_GL: egl
      OMP_NUM_THREADS: "1"
      MAC_CONFIG: /etc/mac/mac.toml
      MAC_CONNECT: tcp/router:7447
    depends_on: [router, replay, learner]
    stop_grace_period: 30s
    volumes:
      - ./config:/etc/mac:ro

volumes:
  runs: {}
