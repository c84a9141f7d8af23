# MAC on one Docker (or Podman) host: a Zenoh router, the replay, the learner and N actors (a star: every service
# is a Zenoh client of the router), on a locked bus: mutual TLS on every link and access control at the router.
# From this folder:
#
#   mac certs --out certs --actors 8 --run compose --host router     # once: the CA and one identity per service
#   docker compose up -d --build --scale actor=4                     # at most as many actors as certificates
#   mac status --connect tls/127.0.0.1:7447 --run compose --certs certs --once   # the operator identity
#   docker compose stop                          # actors, then learner (checkpoint), then replay (snapshot)
#
# Podman (podman-compose) and hosts without a registry: deploy/README.md. Services always start with --resume:
# after a restart or `up` again, the learner continues from its checkpoint and the replay from its snapshot, both
# in the `runs` volume. The router's port is published on 127.0.0.1 only unless MAC_PUBLISH_ADDR opens it (actors
# on other hosts: deploy/README.md). Certificates: MAC_CERTS (default ./certs), mounted read-only at /certs-in;
# deploy/entrypoint.sh gives each container its own identity only. The CA's key is never in it: `mac certs` keeps
# it in certs-ca/ next to it, which no container mounts. Run settings: config/mac.toml.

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
  # No privilege beyond what deploy/entrypoint.sh needs as root to hand the service its own identity (read the
  # mounted 0600 keys, install them owned by mac, claim a lock, switch user); setpriv drops even those before
  # the service runs, and no-new-privileges keeps any setuid file from giving them back.
  cap_drop: [ALL]
  cap_add: [CHOWN, DAC_OVERRIDE, FOWNER, SETUID, SETGID, KILL]  # KILL: tini (root, PID 1) forwards stop signals to the service's user
  security_opt: ["no-new-privileges:true"]

services:
  router:
    <<: *mac-service
    # `mac router` in the project image: mutual TLS as identity `router`, the access rules of `mac certs --run`
    # (certs/acl.json), listening on every interface inside the compose network only.
    command: ["mac", "router", "--listen", "tls/0.0.0.0:7447", "--certs", "/run/mac/certs"]
    environment:
      MAC_IDENTITY: router
      RUST_LOG: ${RUST_LOG:-warn}
    volumes:
      - ${MAC_CERTS:-./certs}:/certs-in:ro
    ports:
      # On this host's loopback only. For actors on other hosts open it on one interface explicitly, e.g.
      # MAC_PUBLISH_ADDR=10.0.0.5 (or 0.0.0.0 for all); MAC_PUBLISH_PORT picks the host port.
      - "${MAC_PUBLISH_ADDR:-127.0.0.1}:${MAC_PUBLISH_PORT:-7447}:7447/tcp"

  replay:
    <<: *mac-service
    # Connects to the config's `listen` (tls/router:7447) with the config's [bus] settings.
    command: ["python", "-m", "services.replay", "--config", "/etc/mac/mac.toml", "--id", "0", "--resume"]
    environment:
      MAC_IDENTITY: replay
      MUJOCO_GL: egl
      OMP_NUM_THREADS: "1"
    depends_on: [router]
    stop_grace_period: 180s  # the final snapshot of a full 500 000-transition buffer takes a while
    volumes:
      - ./config:/etc/mac:ro
      - ${MAC_CERTS:-./certs}:/certs-in:ro
      - runs:/runs

  learner:
    <<: *mac-service
    command: ["python", "-m", "services.learner", "--config", "/etc/mac/mac.toml", "--id", "0", "--resume"]
    environment:
      MAC_IDENTITY: learner
      MUJOCO_GL: egl
      OMP_NUM_THREADS: "1"
    depends_on: [router, replay]
    stop_grace_period: 60s
    volumes:
      - ./config:/etc/mac:ro
      - ${MAC_CERTS:-./certs}:/certs-in:ro
      - runs:/runs

  evaluator:
    <<: *mac-service
    # Held-out success of the newest weights every [evaluator] every_s seconds; the learner keeps best.pt.
    command: ["python", "-m", "services.evaluator", "--config", "/etc/mac/mac.toml", "--id", "0", "--resume"]
    environment:
      MAC_IDENTITY: evaluator
      MUJOCO_GL: egl
      OMP_NUM_THREADS: "1"
    depends_on: [router, learner]
    stop_grace_period: 30s
    volumes:
      - ./config:/etc/mac:ro
      - ${MAC_CERTS:-./certs}:/certs-in:ro
      - runs:/runs

  actor:
    # No container_name and no published port: `--scale actor=N` starts N of these. Each claims a free actor
    # certificate (a lock in the shared `claims` volume) and takes that certificate's id as its own.
    <<: *mac-service
    # Setting the entrypoint drops the image's CMD: extra actor arguments go in `command:`.
    entrypoint: ["tini", "--", "sh", "/opt/mac/deploy/entrypoint.sh", "sh", "/opt/mac/deploy/actor-entrypoint.sh"]
    environment:
      MAC_IDENTITY: actor
      MUJOCO_GL: egl
      OMP_NUM_THREADS: "1"
      MAC_CONFIG: /etc/mac/mac.toml
    depends_on: [router, replay, learner]
    stop_grace_period: 30s
    volumes:
      - ./config:/etc/mac:ro
      - ${MAC_CERTS:-./certs}:/certs-in:ro
      - claims:/claims

volumes:
  runs: {}
  claims: {}
