"""Visual-force correction as one component: frames and a world in, wrenches out.

- ``interface``: what the twin core calls (:class:`Corrector`) and exchanges with it
  (:class:`WorldView`, :class:`Correction`);
- ``frames``: ingest and freshness (:class:`FrameStore`, :class:`WallClock`, :class:`SimClock`);
- ``estimator``: the device side (buffers, static layer, graphs, the Adam refinement);
- ``controller``: the PID from pose error to wrench;
- ``corrector``: :class:`VisualCorrector`, the three joined.

:class:`VisualCorrector` is imported on first use: it pulls in warp, which a twin
without correction (offline evaluation, the expert) does not need.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .frames import FrameClock, FrameStore, SimClock, WallClock
from .interface import Correction, CorrectionError, Corrector, WorldView

if TYPE_CHECKING:
    from .corrector import VisualCorrector

__all__ = ["Correction", "CorrectionError", "Corrector", "FrameClock", "FrameStore",
           "SimClock", "VisualCorrector", "WallClock", "WorldView"]


def __getattr__(name: str) -> Any:
    if name == "VisualCorrector":
        from .corrector import VisualCorrector

        return VisualCorrector
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
