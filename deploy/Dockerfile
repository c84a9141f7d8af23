# The MAC project image: replay, learner and actor services (CPU torch, MuJoCo rendering offscreen via EGL/Mesa).
# Build from the repository root (deploy/docker-compose.yml does this for you):
#   docker build -f deploy/Dockerfile -t mac-squeeze .
# Where no registry is reachable, build the base from Debian packages first (deploy/README.md, "Podman"):
#   deploy/build-base.sh
#   podman build --network host -f deploy/Dockerfile --build-arg BASE=localhost/mac-base:bookworm -t mac-squeeze .
#
# deploy/local/ (ignored by git, optional) feeds the build stage only, never the final image:
#   torch-2.13.0*.whl         installed instead of downloading torch from PyTorch's CPU index
#   ca-certificates.crt       the CA bundle pip trusts (a host whose egress goes through a TLS proxy)
ARG BASE=python:3.11-slim

# ------------------------------------------------------------------------------------ build: the dependencies
FROM ${BASE} AS deps
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH
# One venv in both bases (bookworm's own python3 is externally managed: pip refuses to install into it).
RUN python3 -m venv /opt/venv
COPY deploy/local/ /tmp/local/
# torch first, the CPU build: a plain `torch` requirement would pull a multi-GB CUDA build.
RUN set -eu; \
    if [ -f /tmp/local/ca-certificates.crt ]; then export PIP_CERT=/tmp/local/ca-certificates.crt; fi; \
    wheel=$(ls /tmp/local/torch-2.13.0*.whl 2>/dev/null | head -n 1); \
    if [ -n "$wheel" ]; then pip install "$wheel"; \
    else pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0; fi
WORKDIR /opt/mac
# Dependencies in their own layer: editing the code does not reinstall them. setuptools too, so that the
# project itself installs offline below (--no-build-isolation).
COPY pyproject.toml README.md ./
COPY common/__init__.py common/__init__.py
COPY services/__init__.py services/__init__.py
COPY mac/__init__.py mac/__init__.py
RUN set -eu; \
    if [ -f /tmp/local/ca-certificates.crt ]; then export PIP_CERT=/tmp/local/ca-certificates.crt; fi; \
    pip install "setuptools>=68" . && pip uninstall -y mac-squeeze

# ------------------------------------------------------------------------------------------ the final image
FROM ${BASE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    OMP_NUM_THREADS=1 \
    LP_NUM_THREADS=0

# EGL through glvnd + Mesa (llvmpipe renders on the CPU: no GPU or X server needed) and tini as PID 1.
# The local base (Dockerfile.base) has them already; python:3.11-slim gets them here.
RUN set -eu; pkgs="libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglvnd0 libgl1 libopengl0 libgbm1 tini"; \
    if ! dpkg-query -W $pkgs >/dev/null 2>&1; then \
        apt-get update && apt-get install -y --no-install-recommends $pkgs && rm -rf /var/lib/apt/lists/*; \
    fi

# The services run as an unprivileged user; /runs (the compose volume) starts out owned by it.
RUN groupadd --system --gid 10001 mac \
    && useradd --system --uid 10001 --gid mac --create-home --home-dir /home/mac --shell /usr/sbin/nologin mac \
    && install -d -o mac -g mac /runs

COPY --from=deps /opt/venv /opt/venv
WORKDIR /opt/mac
# Only what runs, named one by one: the classic builder ignores Dockerfile.dockerignore (BuildKit reads it).
COPY pyproject.toml README.md ./
COPY common common
COPY services services
COPY mac mac
COPY benchmarks benchmarks
COPY models models
# deploy/ file by file: deploy/local (a torch wheel, a CA bundle) stays out of this image.
COPY deploy/entrypoint.sh deploy/actor-entrypoint.sh deploy/
COPY deploy/config deploy/config
COPY deploy/zenoh deploy/zenoh
# Offline: every dependency is in the venv already.
RUN pip install --no-deps --no-build-isolation . \
    && python -m common.gym_plugin \
    && rm -rf build /opt/mac/*.egg-info \
    && chmod +x deploy/entrypoint.sh deploy/actor-entrypoint.sh
# The source tree comes first on sys.path, so the shipped VAE (models/vae-<H>x<W>.pt, found next to the
# sources) is the one in this image.
ENV PYTHONPATH=/opt/mac

# Fail the build, not the first actor, when EGL rendering does not work (as the services' user).
USER mac
RUN python -c "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); r = mujoco.Renderer(m, 8, 8); \
r.update_scene(mujoco.MjData(m)); r.render(); print('EGL rendering works')"

# The container starts as root only for deploy/entrypoint.sh: it copies this service's own certificate and key
# (MAC_IDENTITY) out of the read-only /certs-in mount, then runs the command as mac (setpriv, util-linux).
USER root
# tini is PID 1: it forwards SIGTERM (`compose stop`) to the service, which then writes its final checkpoint or
# replay snapshot, and it reaps zombies.
ENTRYPOINT ["tini", "--", "sh", "/opt/mac/deploy/entrypoint.sh"]
CMD ["mac", "--help"]
