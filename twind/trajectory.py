"""The active trajectory of every world: q'_desired advances through m waypoints over horizon H.

Waypoint k is reached at (k + 1) * H / m seconds after the start; between
waypoints q' is interpolated linearly (the paper moves q' to the next waypoint
every H/m; interpolating avoids 30 Hz steps in the drive targets). When the
last waypoint is reached it is held and the trajectory is marked done. A new
trajectory starts from the q' in force when it arrives.

``TrajectoryBatch`` holds this for N worlds as plain arrays (it is part of the
saved twin state); ``TrajectoryFollower`` is the one-world view of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from realissim.protocol.limits import DOF

# the arrays that make up a batch, in save order
FIELDS = ("q_hold", "waypoints", "m", "horizon", "t0", "last_q", "last_index", "last_progress",
          "last_done")


@dataclass
class TrajectoryPoint:
    """Where one world's trajectory is at one instant."""

    q_des: np.ndarray
    index: int  # waypoint being approached, -1 when no trajectory ever ran
    progress: float
    done: bool


@dataclass
class TrajectoryPoints:
    """Where every world's trajectory is at one instant (arrays over worlds)."""

    q_des: np.ndarray  # (N, 7)
    index: np.ndarray  # (N,) int
    progress: np.ndarray  # (N,)
    done: np.ndarray  # (N,) bool

    def world(self, i: int) -> TrajectoryPoint:
        """The point of world ``i``."""
        return TrajectoryPoint(self.q_des[i].copy(), int(self.index[i]),
                               float(self.progress[i]), bool(self.done[i]))


class TrajectoryBatch:
    """The trajectories of N worlds; ``m == 0`` marks a world that holds ``q_hold``."""

    def __init__(self, q_init: np.ndarray, nworld: int = 1, capacity: int = 32):
        q0 = np.broadcast_to(np.asarray(q_init, np.float64), (nworld, DOF))
        self.nworld = nworld
        self.q_hold = q0.copy()
        self.waypoints = np.zeros((nworld, capacity, DOF + 1))
        self.m = np.zeros(nworld, np.int64)
        self.horizon = np.ones(nworld)
        self.t0 = np.zeros(nworld)
        self.ids = [""] * nworld
        self.last_q = q0.copy()
        self.last_index = np.full(nworld, -1, np.int64)
        self.last_progress = np.zeros(nworld)
        self.last_done = np.ones(nworld, bool)
        # the times of the last ``at`` of a multi-world batch, until a command changes a
        # trajectory: its points are the last_* fields, so asking again at those times is a
        # lookup (the eval loop computes the next tick's points while the device steps)
        self._memo: np.ndarray | None = None

    # ------------------------------------------------------------ commands
    def start(self, world: int, waypoints: np.ndarray, horizon: float, now: float,
              ident: str = "") -> None:
        """Begin a trajectory in ``world`` at sim time ``now`` from its current q'."""
        w = np.asarray(waypoints, np.float64)
        if w.ndim != 2 or w.shape[1] != DOF + 1 or len(w) < 1:
            raise ValueError(f"waypoints must be (m >= 1, {DOF + 1}), got {w.shape}")
        self._reserve(len(w))
        self._memo = None
        self.q_hold[world] = self.last_q[world]
        self.waypoints[world, : len(w)] = w
        self.m[world] = len(w)
        self.horizon[world] = float(horizon)
        self.t0[world] = now
        self.ids[world] = ident

    def start_many(self, worlds: np.ndarray, waypoints: np.ndarray, horizon: float,
                   now: np.ndarray, ident: str = "") -> None:
        """Begin trajectories in ``worlds`` at once: ``waypoints`` (k, m, 8), times ``now`` (k,)."""
        w = np.asarray(waypoints, np.float64)
        worlds = np.asarray(worlds, np.int64)
        if w.ndim != 3 or w.shape[0] != len(worlds) or w.shape[2] != DOF + 1 or w.shape[1] < 1:
            raise ValueError(f"waypoints must be ({len(worlds)}, m, {DOF + 1}), got {w.shape}")
        m = w.shape[1]
        self._reserve(m)
        self._memo = None
        self.q_hold[worlds] = self.last_q[worlds]
        self.waypoints[worlds, :m] = w
        self.m[worlds] = m
        self.horizon[worlds] = float(horizon)
        self.t0[worlds] = np.broadcast_to(np.asarray(now, np.float64), (len(worlds),))
        for k in worlds.tolist():
            self.ids[k] = ident

    def _reserve(self, m: int) -> None:
        """Room for ``m`` waypoints in every world (capacity only grows)."""
        if m > self.waypoints.shape[1]:
            grown = np.zeros((self.nworld, m, DOF + 1))
            grown[:, : self.waypoints.shape[1]] = self.waypoints
            self.waypoints = grown

    def hold(self, world: int | np.ndarray, q: np.ndarray) -> None:
        """Cancel the trajectory of ``world`` (an index or an array of them) and hold ``q``
        (after a reset): no trajectory, so its id is cleared too."""
        self._memo = None
        self.q_hold[world] = q
        self.m[world] = 0
        for k in np.atleast_1d(world).tolist():
            self.ids[k] = ""
        self.last_q[world] = q
        self.last_index[world] = -1
        self.last_progress[world] = 0.0
        self.last_done[world] = True

    # ------------------------------------------------------------ evaluation
    def at(self, now: np.ndarray) -> TrajectoryPoints:
        """q'_desired of every world at sim times ``now`` (N,); finished trajectories end."""
        now = np.broadcast_to(np.asarray(now, np.float64), (self.nworld,))
        if self.nworld == 1:
            return self._at_one(float(now[0]))
        if self._memo is not None and np.array_equal(self._memo, now):
            # asked again at the same times with no command between: the same points (the
            # first call already ended what finished)
            return self._last_points()
        q = self.q_hold.copy()
        index, progress = self.last_index.copy(), self.last_progress.copy()
        done = np.ones(self.nworld, bool)
        act = np.nonzero(self.m > 0)[0]
        if len(act):
            m = self.m[act]
            s = (now[act] - self.t0[act]) / (self.horizon[act] / m)
            fin = s >= m
            k = np.where(fin, m - 1, np.maximum(0, np.floor(s)).astype(np.int64))
            k = np.minimum(k, m - 1)
            frac = np.clip(s - k, 0.0, 1.0)[:, None]
            # only the two waypoints in use per world: copying every world's whole chunk
            # cost more than the rest of the tick's host work at thousands of worlds
            here = self.waypoints[act, k]
            target = here[:, :DOF]
            before = self.waypoints[act, np.maximum(k - 1, 0), :DOF]
            prev = np.where((k == 0)[:, None], self.q_hold[act], before)
            moving = prev + frac * (target - prev)
            q[act] = np.where(fin[:, None], target, moving)
            index[act] = k
            progress[act] = here[:, DOF]
            done[act] = fin
            ended = act[fin]
            self.q_hold[ended] = q[ended]
            self.m[ended] = 0
        self.last_q, self.last_index, self.last_progress, self.last_done = (
            q, index, progress, done)
        self._memo = now.copy()
        return self._last_points()

    def _last_points(self) -> TrajectoryPoints:
        """The points of the last ``at`` (copies: callers may keep or change them)."""
        return TrajectoryPoints(self.last_q.copy(), self.last_index.copy(),
                                self.last_progress.copy(), self.last_done.copy())

    def _at_one(self, now: float) -> TrajectoryPoints:
        """``at`` for a batch of one world in scalars (the online twin: ~5x less overhead);
        the same arithmetic as the vector path, so the same numbers."""
        m = int(self.m[0])
        if m == 0:
            q, k, prog, done = self.q_hold[0].copy(), int(self.last_index[0]), \
                float(self.last_progress[0]), True
        else:
            s = (now - float(self.t0[0])) / (float(self.horizon[0]) / m)
            wp = self.waypoints[0]
            done = s >= m
            if done:
                k = m - 1
                q = wp[k, :DOF].copy()
            else:
                k = min(max(0, int(np.floor(s))), m - 1)
                frac = min(max(s - k, 0.0), 1.0)
                prev = self.q_hold[0] if k == 0 else wp[k - 1, :DOF]
                q = prev + frac * (wp[k, :DOF] - prev)
            prog = float(wp[k, DOF])
            if done:
                self.q_hold[0] = q
                self.m[0] = 0
        self.last_q[0] = q
        self.last_index[0], self.last_progress[0], self.last_done[0] = k, prog, done
        return TrajectoryPoints(q[None].copy(), np.array([k]), np.array([prog]),
                                np.array([done]))

    # ------------------------------------------------------------ state
    def arrays(self) -> dict[str, np.ndarray]:
        """Every field as arrays (for saving); ids as a unicode array."""
        out = {f: np.array(getattr(self, f)) for f in FIELDS}
        out["ids"] = np.array(self.ids, dtype=str)
        return out

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Replace every world from ``arrays`` (as written by :meth:`arrays`)."""
        n = len(arrays["m"])
        if n != self.nworld:
            raise ValueError(f"trajectory state holds {n} worlds, this batch {self.nworld}")
        self._memo = None
        for f in FIELDS:
            setattr(self, f, np.array(arrays[f]))
        self.ids = [str(s) for s in arrays["ids"]]

    def copy_world(self, src: TrajectoryBatch, i: int, worlds: np.ndarray) -> None:
        """Copy world ``i`` of ``src`` into ``worlds`` of this batch."""
        self._memo = None
        self._reserve(src.waypoints.shape[1])
        for f in FIELDS:
            mine, theirs = getattr(self, f), getattr(src, f)
            if f == "waypoints":
                mine[worlds] = 0.0
                mine[worlds, : theirs.shape[1]] = theirs[i]
            else:
                mine[worlds] = theirs[i]
        for j in np.atleast_1d(worlds):
            self.ids[int(j)] = src.ids[i]


class TrajectoryFollower:
    """One world's trajectory (world 0 of a batch of one)."""

    def __init__(self, q_init: np.ndarray):
        self.batch = TrajectoryBatch(q_init, 1)

    @property
    def id(self) -> str:
        return self.batch.ids[0]

    def start(self, waypoints: np.ndarray, horizon: float, now: float, ident: str = "") -> None:
        """Begin a trajectory at sim time ``now`` from the current q'_desired."""
        self.batch.start(0, waypoints, horizon, now, ident)

    def hold(self, q: np.ndarray) -> None:
        """Cancel any trajectory and hold ``q`` (after a reset)."""
        self.batch.hold(0, q)

    def at(self, now: float) -> TrajectoryPoint:
        """q'_desired at sim time ``now``."""
        return self.batch.at(np.array([now])).world(0)
