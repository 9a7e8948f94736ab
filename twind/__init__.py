"""Real-is-Sim twin daemon: scene, physics, rendering, correction, the tick loop and its CLI.

The public API, imported lazily (``import realissim.twind`` loads no MuJoCo or warp)::

    from realissim.twind import load_scene, build, make_state, step, Control, Twin
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Scene": ".scene", "SceneError": ".scene", "load_scene": ".scene",
    "shipped_scenes": ".scene",
    "TwinModel": ".core", "TwinState": ".core", "Control": ".core", "Observation": ".core",
    "StateFileError": ".core", "build": ".core", "make_state": ".core", "step": ".core",
    "fork": ".core", "load_state": ".core",
    "Twin": ".twin", "TickOutput": ".twin", "CommandError": ".twin",
    "TwinServer": ".server",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
