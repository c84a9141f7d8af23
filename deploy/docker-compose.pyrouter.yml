# Override: the router as `python deploy/router.py` in the project image, where the eclipse/zenoh image cannot be
# pulled. Same settings file (zenoh/router.json5), same port. From this folder:
#   docker compose -f docker-compose.yml -f docker-compose.pyrouter.yml up -d --build --scale actor=4
# Only the entrypoint changes: router.py takes zenohd's `-c <file>`, so the base file's command stays as it is
# (podman-compose 1.0.3 appends an override's list to the base list instead of replacing it).
services:
  router:
    image: ${MAC_IMAGE:-mac-squeeze:latest}
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        BASE: ${MAC_BASE:-python:3.11-slim}
    init: false  # the image's entrypoint is tini already
    entrypoint: ["tini", "--", "python", "deploy/router.py"]
