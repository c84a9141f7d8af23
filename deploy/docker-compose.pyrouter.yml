# Override: the router as `python deploy/router.py` in the project image, where the eclipse/zenoh image cannot be
# pulled. Same settings file (zenoh/router.json5), same port. From this folder:
#   docker compose -f docker-compose.yml -f docker-compose.pyrouter.yml up -d --build --scale actor=4
services:
  router:
    image: mac-squeeze:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    command: ["python", "deploy/router.py", "--config", "/etc/zenoh/router.json5"]
