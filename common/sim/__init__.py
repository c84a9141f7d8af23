"""MuJoCo simulation of the squeezable drone: MJCF, controller, scene, depth camera, Gymnasium env."""

import os

# Offscreen rendering on the CPU goes through EGL (Mesa llvmpipe); it must be chosen before mujoco
# is imported. One llvmpipe thread per process unless the user says otherwise: actors share cores.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
