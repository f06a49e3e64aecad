"""Test-session setup shared by every module."""

import ctypes.util
import os
import sys

# MuJoCo's own renderer (the plain-MuJoCo reference in test_sim) needs a headless OpenGL backend; EGL works
# with Mesa's software driver and with NVIDIA's. Set before anything imports mujoco, and only where an EGL
# library exists: mujoco sets up the backend named by MUJOCO_GL when it is imported.
if sys.platform.startswith("linux") and ctypes.util.find_library("EGL"):
    os.environ.setdefault("MUJOCO_GL", "egl")
