"""Tip targets -> joint trajectories: the workspace bound and the IK chain behind teleop.

Each command is a short trajectory of m waypoints, one per twin tick, computed
by chaining IK steps from the q' the twin is holding (``State.q_des``): seeding
from the commanded q', not the measured q, keeps drive lag out of the IK.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from realissim.protocol.limits import DOF
from realissim.protocol.messages import Trajectory

from .ik import PlanarIK


@dataclass(frozen=True)
class Workspace:
    """Where the tip may go: a box on the table intersected with the arm's reach."""

    x: tuple[float, float] = (0.25, 0.80)
    y: tuple[float, float] = (-0.45, 0.45)
    r: tuple[float, float] = (0.30, 0.76)  # distance from the base axis, vertical tool

    def clamp(self, xy: np.ndarray) -> np.ndarray:
        """The closest point of the workspace to ``xy`` (approximately, for the ring)."""
        p = np.array([min(max(xy[0], self.x[0]), self.x[1]),
                      min(max(xy[1], self.y[0]), self.y[1])], np.float64)
        rr = math.hypot(p[0], p[1])
        if rr > self.r[1]:
            p *= self.r[1] / rr
        elif rr < self.r[0]:
            p *= self.r[0] / max(rr, 1e-9)
        return p

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 2) lie inside, ``margin`` m away from the border."""
        xy = np.asarray(xy, np.float64)
        rr = np.linalg.norm(xy, axis=-1)
        return ((xy[..., 0] >= self.x[0] + margin) & (xy[..., 0] <= self.x[1] - margin)
                & (xy[..., 1] >= self.y[0] + margin) & (xy[..., 1] <= self.y[1] - margin)
                & (rr >= self.r[0] + margin) & (rr <= self.r[1] - margin))


class TipDriver:
    """Turns tip targets (one per tick) into ``Trajectory`` commands via the IK."""

    def __init__(self, ik: PlanarIK, tick_dt: float = 1 / 60):
        if not tick_dt > 0:
            raise ValueError(f"tick_dt must be > 0, got {tick_dt}")
        self.ik = ik
        self.tick_dt = float(tick_dt)
        self.sent = 0

    def waypoints(self, q_start: np.ndarray, tips: np.ndarray) -> np.ndarray:
        """(m, 8) waypoints (q', progress) reaching ``tips`` (m, 3) one tick apart."""
        tips = np.asarray(tips, np.float64)
        if tips.ndim != 2 or tips.shape[1] != 3 or len(tips) == 0:
            raise ValueError(f"tips must have shape (m, 3), got {tips.shape}")
        q = np.asarray(q_start, np.float64)
        out = np.zeros((len(tips), DOF + 1))
        for k, t in enumerate(tips):
            q = self.ik.step(q, t[:2], self.tick_dt, height=t[2])
            out[k, :DOF] = q
            out[k, DOF] = (k + 1) / len(tips)
        return out

    def trajectory(self, q_start: np.ndarray, tips: np.ndarray, state_seq: int = -1,
                   ident: str = "teleop") -> Trajectory:
        """A ``Trajectory`` message for ``tips``, horizon m ticks."""
        w = self.waypoints(q_start, tips)
        self.sent += 1
        return Trajectory(w, horizon=len(w) * self.tick_dt, state_seq=state_seq,
                          id=f"{ident}-{self.sent}")
