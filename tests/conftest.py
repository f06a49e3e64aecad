"""Test-session setup shared by every module."""

import os
import sys

# MuJoCo's own renderer (the plain-MuJoCo reference in test_sim) needs a headless OpenGL backend; EGL works
# with Mesa's software driver and with NVIDIA's. Set before anything imports mujoco.
if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")
