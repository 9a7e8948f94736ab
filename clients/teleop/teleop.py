"""Teleoperation logic: operator velocities -> a bounded tip target -> tip targets per tick."""

from __future__ import annotations

import numpy as np

from realissim.policy.driver import Workspace
from realissim.policy.ik import DEFAULT_HEIGHT

from .inputs import Command


class TeleopController:
    """Integrates velocity commands into a target tip position in the plane.

    The target stays inside ``workspace`` and at most ``max_lead`` m ahead of
    where the robot is commanded to be, so it cannot run away from an arm that
    has reached its limits.
    """

    def __init__(self, workspace: Workspace | None = None, speed: float = 0.05,
                 fast_speed: float = 0.15, height: float = DEFAULT_HEIGHT,
                 max_lead: float = 0.03, vertical_speed: float = 0.05):
        if not (speed > 0 and fast_speed > 0):
            raise ValueError(f"speeds must be > 0 m/s, got {speed} and {fast_speed}")
        self.workspace = workspace or Workspace()
        self.speed, self.fast_speed = float(speed), float(fast_speed)
        self.height = float(height)
        self.max_lead = float(max_lead)
        self.vertical_speed = float(vertical_speed)
        self.target: np.ndarray | None = None
        self.z = self.height
        self.velocity = np.zeros(2)

    def reset(self, tip: np.ndarray) -> None:
        """Start from the tip position ``tip`` (x, y[, z]); z then moves to the plane slowly."""
        tip = np.asarray(tip, np.float64)
        self.target = self.workspace.clamp(tip[:2])
        self.z = float(tip[2]) if tip.shape[0] > 2 else self.height
        self.velocity = np.zeros(2)

    @property
    def in_plane(self) -> bool:
        """Whether the target has reached the teleop plane (after a start above it)."""
        return abs(self.z - self.height) < 1e-9

    def update(self, cmd: Command, dt: float, tip_xy: np.ndarray | None = None) -> np.ndarray:
        """Advance the target by the command's velocity over ``dt`` s; returns it."""
        if self.target is None:
            raise RuntimeError("TeleopController.update before reset(tip_xy)")
        v = np.clip(np.array([cmd.vx, cmd.vy], np.float64), -1.0, 1.0)
        n = np.linalg.norm(v)
        if n > 1.0:
            v /= n  # diagonal moves are no faster than straight ones
        self.velocity = v * (self.fast_speed if cmd.fast else self.speed)
        t = self.workspace.clamp(self.target + self.velocity * dt)
        if tip_xy is not None:
            tip = np.asarray(tip_xy, np.float64)[:2]
            lead = t - tip
            d = np.linalg.norm(lead)
            if d > self.max_lead:
                t = tip + lead * (self.max_lead / d)
        self.target = t
        step = self.vertical_speed * dt
        self.z = self.z + min(max(self.height - self.z, -step), step)
        return t.copy()

    def tips(self, m: int, tick_dt: float) -> np.ndarray:
        """Tip targets (m, 3) for the next m ticks: the target moving on at its velocity."""
        if self.target is None:
            raise RuntimeError("TeleopController.tips before reset(tip_xy)")
        out = np.zeros((m, 3))
        for k in range(m):
            out[k, :2] = self.workspace.clamp(self.target + self.velocity * (k + 1) * tick_dt)
            step = self.vertical_speed * (k + 1) * tick_dt
            out[k, 2] = self.z + min(max(self.height - self.z, -step), step)
        return out
