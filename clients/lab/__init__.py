"""realissim-lab: the stand-in real world (own MuJoCo model, EGL cameras, ground truth, robot).

MuJoCo picks its OpenGL backend when it is first imported, so the headless
default is set here, before any lab module imports mujoco. The configuration API
is imported here; the world and the node (MuJoCo, Zenoh) load when first named.
"""

from __future__ import annotations

import ctypes.util
import importlib
import os
from typing import Any


def headless_gl() -> str:
    """MUJOCO_GL for a headless process: ``egl`` where libEGL is installed, else ``disable``.

    With MUJOCO_GL=egl and no libEGL (a GPU machine without OpenGL), ``import mujoco``
    itself fails (PyOpenGL's AttributeError escapes mujoco's ImportError guard); with
    ``disable`` it imports, the OpenGL renderer says why it is unavailable, and
    ``--renderer auto`` falls back to warp.
    """
    return "egl" if ctypes.util.find_library("EGL") else "disable"


os.environ.setdefault("MUJOCO_GL", headless_gl())
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from .config import LabConfig, LabConfigError, load_config, parse_config  # noqa: E402

_LAZY = {"LabWorld": ".world", "CommandError": ".world", "LabNode": ".node",
         "LabStats": ".node", "Lab": ".lab"}

__all__ = ["LabConfig", "LabConfigError", "headless_gl", "load_config", "parse_config", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
