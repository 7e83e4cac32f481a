"""Safe MAMuJoCo tasks on the ``mujoco`` package, the agent graph and the vectorised env."""

import ctypes.util
import os
import sys

# mujoco picks its offscreen GL backend once, when it is imported. Where EGL exists (Mesa's
# works without a GPU or display) make it the default, so `safehop eval --video` renders on
# a headless machine; MUJOCO_GL set by the user wins.
if sys.platform.startswith("linux") and ctypes.util.find_library("EGL"):
    os.environ.setdefault("MUJOCO_GL", "egl")
