"""The robot side of the follower: one small interface, three backends (fake, lab, franka)."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class BackendError(RuntimeError):
    """A robot backend cannot be opened or has lost its robot; the message says why."""


class Backend(Protocol):
    """A robot the follower drives at 1 kHz with joint position commands.

    ``paced`` backends block in ``read`` until the robot's next control cycle and report
    in ``elapsed_cycles`` how many cycles passed since the previous read (libfranka's
    ``readOnce`` duration); the others leave time keeping to the caller.
    """

    paced: bool
    elapsed_cycles: int

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured joint positions and velocities (7,), (7,)."""
        ...

    def command(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Joint position (and velocity) command of one control cycle."""
        ...

    def stop(self) -> None:
        """End the motion; the last command must have been at rest."""
        ...
