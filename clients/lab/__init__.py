"""realissim-lab: the stand-in real world (own MuJoCo model, EGL cameras, ground truth, robot).

MuJoCo picks its OpenGL backend when it is first imported, so the headless
default is set here, before any lab module imports mujoco.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
