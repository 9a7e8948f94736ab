"""realissim-camera: camera grabbers (RealSense, OpenCV, MCAP replay) publishing to the twin.

Backends sit side by side behind :class:`base.CameraSource`; :mod:`publisher` is the
capture/publish loop as a library (drop-not-queue, reconnects) and the wire every
camera publishes through (the lab's too), :mod:`main` the CLI.

The public API is importable from here; OpenCV and Zenoh load only when a publishing
name is first used, so ``import realissim.clients.camera`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

from .base import CameraConfigError, CameraError, CameraSource, EndOfStream, check_image
from .slot import LatestSlot

_LAZY = {"CameraWire": ".publisher", "Grabber": ".publisher", "GrabberConfig": ".publisher",
         "GrabberStats": ".publisher", "encode_frame": ".publisher",
         "Calibration": ".calib", "load_calibration": ".calib"}

__all__ = ["CameraConfigError", "CameraError", "CameraSource", "EndOfStream", "LatestSlot",
           "check_image", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
