"""Test-wide settings: offscreen rendering before anything imports MuJoCo.

(Torch-using test modules set one torch thread themselves.)
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
