"""MuJoCo simulation of the squeezable drone: MJCF, controller, scene, depth camera, Gymnasium env."""

import os

# Offscreen rendering on the CPU goes through EGL (Mesa llvmpipe); it must be chosen before mujoco
# is imported. llvmpipe rasterizes in the calling thread (LP_NUM_THREADS=0) unless the user says
# otherwise: a 64 x 112 depth image is too small to split, and a rasterizer thread of its own costs a
# hand-off per frame (env step 3.0 ms with one such thread, 2.1 ms without, same pixels).
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")
