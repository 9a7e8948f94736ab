"""What the twin core and the correction exchange: the world it reads, the wrench it returns."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from realissim.protocol.messages import CameraFrame, CameraInfo


class CorrectionError(ValueError):
    """A scene the correction cannot run on (e.g. real cameras of different sizes)."""


@dataclass
class WorldView:
    """One world as the correction reads it (numpy float64, read only)."""

    sim_time: float
    q: np.ndarray  # (7,)
    body_pos: np.ndarray  # (B, 3) body origin, as State.bodies
    body_quat: np.ndarray  # (B, 4)
    body_linvel: np.ndarray  # (B, 3) COM velocity
    body_angvel: np.ndarray  # (B, 3) world angular velocity
    link_pos: np.ndarray  # (nlink, 3) every model body
    link_quat: np.ndarray  # (nlink, 4)


@dataclass
class Correction:
    """One correction: the wrench on every body and what ``sync.cameras`` reports."""

    wrench: np.ndarray  # (B, 6) world frame at each body's COM
    cameras: dict[str, dict] = field(default_factory=dict)  # used, age_ms, frame_stamp, ...
    warning: str | None = None  # a stage that failed this tick and recovered


@runtime_checkable
class Corrector(Protocol):
    """Visual-force correction C(s_t, o_rgb): decoded frames and one world in, wrenches out."""

    def correct(self, frames: Mapping[str, CameraFrame], world: WorldView,
                wall_now: float) -> Correction:
        """The wrench for this tick; never raises because of a frame's content."""
        ...

    def reset(self) -> None:
        """Forget the estimates (after a teleport of the twin)."""
        ...

    def set_calibration(self, camera: str, info: CameraInfo) -> str | None:
        """Use new calibration for ``camera``; returns the reason if it is refused."""
        ...
