# The MAC project image: replay, learner and actor services (CPU torch, MuJoCo rendering offscreen via EGL/Mesa).
# Build from the repository root (deploy/docker-compose.yml does this for you):
#   docker build -f deploy/Dockerfile -t mac-squeeze .
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    OMP_NUM_THREADS=1 \
    LP_NUM_THREADS=1

# EGL through glvnd + Mesa (llvmpipe renders on the CPU: no GPU or X server needed).
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libglvnd0 libgl1 libopengl0 libgbm1 \
    && rm -rf /var/lib/apt/lists/*

# torch first, the CPU build from PyTorch's CPU index: a plain `torch` requirement would pull a CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /opt/mac
# Dependencies in their own layer: editing the code does not reinstall them.
COPY pyproject.toml README.md ./
COPY common/__init__.py common/__init__.py
COPY services/__init__.py services/__init__.py
COPY mac/__init__.py mac/__init__.py
RUN pip install . && pip uninstall -y mac-squeeze

# Only what runs, named one by one: the classic builder ignores Dockerfile.dockerignore (BuildKit reads it).
COPY common common
COPY services services
COPY mac mac
COPY models models
COPY deploy deploy
RUN pip install . \
    && python -m common.gym_plugin \
    && chmod +x deploy/actor-entrypoint.sh
# The source tree comes first on sys.path, so the shipped VAE (models/vae-<H>x<W>.pt, found next to the
# sources) is the one in this image.
ENV PYTHONPATH=/opt/mac

# Fail the build, not the first actor, when EGL rendering does not work.
RUN python -c "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); r = mujoco.Renderer(m, 8, 8); \
r.update_scene(mujoco.MjData(m)); r.render(); print('EGL rendering works')"

CMD ["mac", "--help"]
