"""The active trajectory: q'_desired advances through m waypoints over horizon H."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TrajectoryPoint:
    """Where the active trajectory is at one instant."""

    q_des: np.ndarray
    index: int  # waypoint being approached, -1 when no trajectory ever ran
    progress: float
    done: bool


class TrajectoryFollower:
    """Holds q'_desired; a new trajectory starts from the q' in force when it arrives.

    Waypoint k is reached at (k + 1) * H / m seconds after the start; between
    waypoints q' is interpolated linearly (the paper moves q' to the next waypoint
    every H/m; interpolating avoids 30 Hz steps in the drive targets). When the
    last waypoint is reached it is held and the trajectory is marked done.
    """

    def __init__(self, q_init: np.ndarray):
        self.q_hold = np.asarray(q_init, np.float64).copy()
        self.waypoints: np.ndarray | None = None
        self.horizon = 1.0
        self.t0 = 0.0
        self.id = ""
        self._last = TrajectoryPoint(self.q_hold.copy(), -1, 0.0, True)

    def start(self, waypoints: np.ndarray, horizon: float, now: float, ident: str = "") -> None:
        """Begin a trajectory at sim time ``now`` from the current q'_desired."""
        self.q_hold = self._last.q_des.copy()
        self.waypoints = np.asarray(waypoints, np.float64)
        self.horizon = float(horizon)
        self.t0 = now
        self.id = ident

    def hold(self, q: np.ndarray) -> None:
        """Cancel any trajectory and hold ``q`` (after a reset)."""
        self.q_hold = np.asarray(q, np.float64).copy()
        self.waypoints = None
        self._last = TrajectoryPoint(self.q_hold.copy(), -1, 0.0, True)

    def at(self, now: float) -> TrajectoryPoint:
        """q'_desired at sim time ``now``."""
        w = self.waypoints
        if w is None:
            self._last = TrajectoryPoint(self.q_hold.copy(), self._last.index,
                                         self._last.progress, True)
            return self._last
        m = len(w)
        dt = self.horizon / m
        s = (now - self.t0) / dt
        if s >= m:
            k, q = m - 1, w[-1, :7].copy()
            done = True
        else:
            k = max(0, int(np.floor(s)))
            frac = min(max(s - k, 0.0), 1.0)
            prev = self.q_hold if k == 0 else w[k - 1, :7]
            q = prev + frac * (w[k, :7] - prev)
            done = False
        self._last = TrajectoryPoint(q, k, float(w[k, 7]), done)
        if done:
            self.q_hold, self.waypoints = q.copy(), None
        return self._last
