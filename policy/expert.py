"""The scripted PushT expert: planned pushes, no learning.

Each plan looks at the block pose, rolls a quasi-static push model
(:mod:`.pushing`) for every contact point on the block's outline x a few push
directions x a few push lengths, and takes the push with the best predicted
progress per second (pose error reduction over approach + push time). The
pusher reaches the push's start point in the table plane when the straight way
is clear of the block, and otherwise retreats, lifts over the block and comes
down beside it (never onto it). After every push it re-plans from the observed
pose, until the block is within tolerance of the goal.

The expert is a tip-target source: :meth:`PushTExpert.tips` gives the tip
positions for the next ticks; :class:`~.driver.TipDriver` turns them into
``Trajectory`` commands. It works from the twin's ``SceneDescription`` only, so
the same object drives the twin over Zenoh (``realissim-teleop --expert``) and
in-process on the daemon's side (``twind eval-expert``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from realissim.protocol.messages import State
from realissim.protocol.poses import yaw_from_quat
from realissim.protocol.scene import SceneDescription

from .driver import Workspace
from .ik import PlanarIK
from .pushing import (
    BlockShape,
    edge_span,
    first_contact,
    pose_cost,
    pose_error,
    rot2,
    simulate_pushes,
    to_body,
    to_world,
)

TICK_DT = 1.0 / 60.0


@dataclass
class ExpertConfig:
    """Tunable parameters of the expert (lengths in m, speeds in m/s, angles in rad)."""

    push_height: float = 0.010  # tip height while pushing: the side meets the spheres' equator
    safe_height: float = 0.065  # tip height for moving over the block (block top: 25 mm)
    push_speed: float = 0.06
    travel_speed: float = 0.15  # in the table plane, clear of the block
    air_speed: float = 0.25
    vertical_speed: float = 0.15
    gap: float = 0.012  # a push starts this far behind the contact
    clearance: float = 0.005  # pusher-to-block distance kept when not pushing
    lengths: tuple[float, ...] = (0.004, 0.008, 0.015, 0.025, 0.04, 0.06)
    angles: tuple[float, ...] = (-0.35, 0.0, 0.35)
    contact_spacing: float = 0.015
    mu: float = 0.5  # pusher-block friction of the model
    c_scale: float = 0.85  # limit-surface ratio c relative to the mean support radius
    rho: float = 0.115  # m per rad in the pose cost: 5 deg weighs like 1 cm
    pos_tol: float = 0.01  # success: within pos_tol and yaw_tol of the goal
    yaw_tol: float = math.radians(5.0)
    aim: float = 0.6  # the expert stops pushing at this fraction of the tolerances
    settle_s: float = 0.3  # success must hold this long with the pusher clear of the block
    retreat: float = 0.012
    lag_tol: float = 0.008  # the path waits while the arm is further than this behind it


@dataclass
class Push:
    """One planned push (world frame unless noted)."""

    start: np.ndarray  # (2,) pusher centre where the push starts
    direction: np.ndarray  # (2,) unit push direction
    length: float  # pusher travel past the contact point
    travel: float  # pusher travel from ``start`` to the end of the push
    contact_body: np.ndarray  # (2,) contact point on the outline, body frame
    predicted: np.ndarray  # (3,) predicted block pose after the push
    gain: float  # predicted pose cost reduction
    score: float


@dataclass
class Path:
    """A time-stamped polyline of tip positions, sampled by linear interpolation."""

    t: np.ndarray  # (K,) sim times, increasing
    p: np.ndarray  # (K, 3)
    kind: str = "push"

    def at(self, t: np.ndarray) -> np.ndarray:
        """Tip positions (len(t), 3) at sim times ``t`` (held at the ends)."""
        return np.stack([np.interp(t, self.t, self.p[:, k]) for k in range(3)], -1)

    @property
    def end(self) -> float:
        """Sim time at which the path ends."""
        return float(self.t[-1])


def make_path(t0: float, points: list[np.ndarray], speeds: list[float], kind: str) -> Path:
    """A path through ``points`` starting at sim time ``t0``, segment k at ``speeds[k]``."""
    ts, ps = [t0], [np.asarray(points[0], np.float64)]
    for p, v in zip(points[1:], speeds):
        p = np.asarray(p, np.float64)
        d = float(np.linalg.norm(p - ps[-1]))
        if d < 1e-6:
            continue
        ts.append(ts[-1] + d / v)
        ps.append(p)
    if len(ts) == 1:
        ts.append(t0 + TICK_DT)
        ps.append(ps[0])
    return Path(np.array(ts), np.array(ps), kind)


def body_pose(state: State, name: str) -> np.ndarray:
    """(x, y, yaw) of body ``name`` in a ``State`` message."""
    try:
        k = state.bodies.names.index(name)
    except ValueError:
        raise KeyError(f"state has no body {name!r} (bodies: {state.bodies.names})") from None
    p, q = state.bodies.pos[k], state.bodies.quat[k]
    return np.array([p[0], p[1], yaw_from_quat(q)])


class PushPlanner:
    """Chooses the next push for a block pose from all candidate contacts and directions."""

    def __init__(self, shape: BlockShape, pusher_radius: float, cfg: ExpertConfig,
                 workspace: Workspace, spheres: np.ndarray, sphere_radius: float | np.ndarray,
                 seed: int = 0):
        self.shape = BlockShape(shape.centers, shape.halves, shape.com, shape.c * cfg.c_scale)
        self.R = pusher_radius
        self.spheres = np.asarray(spheres, np.float64)[:, :2]
        self.reach = pusher_radius + np.asarray(sphere_radius, np.float64)  # () or (K,)
        self.cfg = cfg
        self.ws = workspace
        self.rng = np.random.default_rng(seed)
        P, N = shape.contacts(pusher_radius, spacing=cfg.contact_spacing)
        lo, hi = edge_span(shape, P, N)
        A = np.array(cfg.angles)
        # every contact x every angle: body-frame push direction = inward normal turned
        self.contact = np.repeat(P, len(A), 0)
        self.normal = np.repeat(N, len(A), 0)
        self.angle = np.tile(A, len(P))
        self.dir_body = np.einsum("cij,cj->ci", rot2(self.angle), -self.normal)
        self.span = (np.repeat(lo, len(A)), np.repeat(hi, len(A)))
        self.lengths = np.array(sorted(cfg.lengths))

    def plan(self, pose: np.ndarray, goal: np.ndarray, tip: np.ndarray,
             rho: float | None = None) -> Push | None:
        """The best push for the block at ``pose`` with the tip at ``tip`` (3,), or None.

        ``rho`` weighs yaw against position in the cost (default: the config's; 0
        plans for position only).
        """
        cfg, R = self.cfg, self.R
        rho = cfg.rho if rho is None else rho
        j0 = float(pose_cost(pose, goal, rho))
        # small random turns of the push directions keep the expert out of cycles
        jitter = self.rng.normal(0.0, 0.03, len(self.angle))
        dir_body = np.einsum("cij,cj->ci", rot2(jitter), self.dir_body)
        d_world = dir_body @ rot2(pose[2]).T
        contact_w = to_world(self.contact, pose)
        normal_w = self.normal @ rot2(pose[2]).T
        centre = contact_w + R * normal_w  # pusher centre touching the contact
        # the pusher meets the edge where its path crosses the offset edge line
        cosang = np.maximum(np.einsum("ci,ci->c", -normal_w, d_world), 0.2)
        start = centre - d_world * (cfg.gap / cosang)[:, None]
        # where the pusher really meets the block: its spheres, not the flat outline
        sph_w = to_world(self.spheres, pose)
        s_touch = first_contact(start, d_world, np.broadcast_to(sph_w, (len(start),)
                                                                + sph_w.shape), self.reach)
        roll = simulate_pushes(self.shape, pose, self.contact, self.normal, d_world,
                               float(self.lengths[-1]), 0.0025, cfg.mu, self.lengths,
                               span=self.span)
        j = pose_cost(roll.poses, goal, rho)  # (C, S)
        gain = j0 - j
        ok = roll.valid & np.isfinite(s_touch)[:, None]
        # start point clear of the block and every pusher position reachable
        clear = self.shape.sdf(to_body(start, pose)) > R + cfg.clearance - 1e-4
        ok &= clear[:, None]
        ok &= self.ws.contains(start, 0.01)[:, None]
        ends = centre[:, None, :] + d_world[:, None, :] * self.lengths[None, :, None]
        ok &= self.ws.contains(ends, 0.01)
        # keep the block where the arm can still push it from every side
        com_after = roll.poses[..., :2] + np.einsum("csij,j->csi", rot2(roll.poses[..., 2]),
                                                    self.shape.com)
        r_now = float(np.linalg.norm(pose[:2]))
        r_after = np.linalg.norm(com_after, axis=-1)
        ok &= (r_after < max(0.62, r_now + 0.005)) & (r_after > min(0.42, r_now - 0.005))
        t_app = self._approach_time(tip, start, pose)
        s_touch = np.where(np.isfinite(s_touch), s_touch, cfg.gap)
        t_push = (s_touch[:, None] + self.lengths[None, :]) / cfg.push_speed
        score = gain / (t_app[:, None] + t_push + 0.2)
        score = np.where(ok & (gain > 1e-4), score, -np.inf)
        if not np.isfinite(score).any():
            return None
        c, s = np.unravel_index(int(np.argmax(score)), score.shape)
        travel = float(s_touch[c] + self.lengths[s])
        return Push(start[c], d_world[c], float(self.lengths[s]), travel, self.contact[c],
                    roll.poses[c, s], float(gain[c, s]), float(score[c, s]))

    def _approach_time(self, tip: np.ndarray, starts: np.ndarray, pose: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        dist = np.linalg.norm(starts - tip[:2], axis=-1)
        t_plane = dist / cfg.travel_speed
        lift = 2 * (cfg.safe_height - cfg.push_height) / cfg.vertical_speed
        t_air = dist / cfg.air_speed + lift + 0.15
        low = tip[2] < cfg.push_height + 0.01
        clear = self.segments_clear(tip[:2], starts, pose) if low else np.zeros(len(starts), bool)
        return np.where(clear, t_plane, t_air)

    def segments_clear(self, a: np.ndarray, b: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Whether straight tip moves from ``a`` to each of ``b`` (C, 2) stay clear of the block.

        A move that starts in contact may leave it: the bound is the smaller of the
        clearance and the start's own distance.
        """
        s = np.linspace(0.0, 1.0, 25)
        pts = a[None, None, :] + (b - a)[:, None, :] * s[None, :, None]
        d = self.shape.sdf(to_body(pts, pose)) - self.R
        d0 = float(self.shape.sdf(to_body(a, pose))) - self.R
        need = min(self.cfg.clearance, d0 - 0.002)
        return (d >= need - 1e-4).all(axis=1)


class PushTExpert:
    """Scripted expert for a pushing task: tip targets from block pose to goal pose."""

    def __init__(self, scene: SceneDescription, body: str = "tblock", ik: PlanarIK | None = None,
                 config: ExpertConfig | None = None, goal: np.ndarray | None = None,
                 workspace: Workspace | None = None, seed: int = 0):
        self.cfg = config or ExpertConfig()
        b = scene.body(body)
        self.body = body
        if goal is None:
            if b.goal is None:
                raise ValueError(f"body {body!r} has no goal_pose in the scene; pass goal=")
            goal = np.array([b.goal.pos[0], b.goal.pos[1], yaw_from_quat(b.goal.quat)])
        self.goal = np.asarray(goal, np.float64)
        self.ik = ik or PlanarIK.from_scene(scene, height=self.cfg.push_height)
        self.R = scene.robot.tool.radius
        self.ws = workspace or Workspace()
        self.shape = BlockShape.from_body(b)
        self.spheres = np.asarray(b.spheres, np.float64)
        self.radii = np.asarray(b.radii, np.float64)  # per sphere (built bodies differ)
        self.planner = PushPlanner(self.shape, self.R, self.cfg, self.ws, self.spheres,
                                   self.radii, seed)
        self.ground = scene.ground.z
        self.middle = np.array([0.52, 0.0])  # a block here can be pushed from every side
        self.path: Path | None = None
        self.push: Push | None = None
        self.done = False
        self.pushes = 0
        self.lifts = 0
        self.failed_plans = 0
        self._last_now: float | None = None
        self.history: list[float] = []  # pose cost at every plan

    # ------------------------------------------------------------ queries
    def errors(self, pose: np.ndarray) -> tuple[float, float]:
        """(position error m, yaw error rad) of a block pose to the goal."""
        dp, dy = pose_error(pose, self.goal)
        return float(dp), float(dy)

    def within(self, pose: np.ndarray, frac: float = 1.0) -> bool:
        """Whether ``pose`` is within ``frac`` x the success tolerances."""
        dp, dy = self.errors(pose)
        return dp < frac * self.cfg.pos_tol and dy < frac * self.cfg.yaw_tol

    def penetration(self, tip: np.ndarray, pose: np.ndarray) -> float:
        """How deep (m) the pusher at ``tip`` (3,) is inside the block's spheres (< 0: apart).

        The pusher is a vertical cylinder from the tip up, the block is spheres;
        this is exact for a tip below the sphere centres and conservative above.
        """
        b = self.spheres
        d_xy = np.linalg.norm(b[:, :2] - to_body(np.asarray(tip)[:2], pose), axis=1)
        dz = np.maximum(tip[2] - (b[:, 2] + self.ground), 0.0)  # tip above the centre
        # distance from each sphere centre to the cylinder (radius R, from the tip up)
        d = np.hypot(np.maximum(d_xy - self.R, 0.0), dz)
        return float(np.max(self.radii - d))

    def tip_clearance(self, tip_xy: np.ndarray, pose: np.ndarray) -> float:
        """Distance (m) between the pusher's side and the block's footprint."""
        return float(self.shape.sdf(to_body(np.asarray(tip_xy)[:2], pose))) - self.R

    def holding(self) -> GoalHold:
        """A fresh timer of this expert's success rule for one episode."""
        return GoalHold(self)

    # ------------------------------------------------------------ acting
    def tips(self, state: State, m: int, tick_dt: float = TICK_DT) -> np.ndarray:
        """Tip targets (m, 3) for the m ticks after ``state``; re-plans as needed."""
        now = state.sim_time
        pose = body_pose(state, self.body)
        tip = self.ik.tip(state.q_des)  # where the robot is commanded to be
        if self.path is not None and self._last_now is not None:
            # geometric path following: while the arm lags its path (joint speed
            # limits), the path waits, so a descent only happens over its start point
            lag = float(np.linalg.norm(tip - self.path.at(np.array([now - 2 * tick_dt]))[0]))
            if lag > self.cfg.lag_tol:
                self.path.t = self.path.t + max(now - self._last_now, 0.0)
        self._last_now = now
        if self.path is None or now >= self.path.end:
            self._replan(now, pose, tip)
        elif self.path.kind == "push" and self.within(pose, self.cfg.aim):
            self._replan(now, pose, tip)  # close enough: stop pushing now
        times = now + tick_dt * np.arange(1, m + 1)
        return self.path.at(times)

    def _replan(self, now: float, pose: np.ndarray, tip: np.ndarray) -> None:
        cfg = self.cfg
        zp = self.ground + cfg.push_height
        j = float(pose_cost(pose, self.goal, cfg.rho))
        self.history.append(j)
        # within tolerance and the last pushes no longer help: stop there
        stalled = len(self.history) > 3 and self.history[-4] - j < 0.001
        if self.within(pose, cfg.aim) or (self.within(pose) and (self.done or stalled)):
            self.done = True
            self.push = None
            self.path = self._park(now, pose, tip)
            return
        self.done = False
        push = self.planner.plan(pose, self.goal, tip)
        if push is None:
            # no push helps from here (the block near the edge of reach, say): bring
            # it back toward the middle of the workspace, then plan for the goal again
            push = self.planner.plan(pose, np.array([*self.middle, pose[2]]), tip, rho=0.0)
        if push is None:
            # nothing predicted to help from here: back off and look again
            self.failed_plans += 1
            self.push = None
            self.path = self._park(now, pose, tip, hold=0.3)
            return
        self.push = push
        self.pushes += 1
        start = np.array([*push.start, zp])
        end = np.array([*(push.start + push.direction * push.travel), zp])
        low = tip[2] < zp + 0.01
        clear = low and bool(self.planner.segments_clear(tip[:2], push.start[None], pose)[0])
        if clear:
            pts, sp = [tip, start, end], [cfg.travel_speed, cfg.push_speed]
        else:
            self.lifts += 1
            pts, sp = self._over(tip, start, pose)
            pts, sp = pts + [end], sp + [cfg.push_speed]
        self.path = make_path(now, pts, sp, "push")

    def _over(self, tip: np.ndarray, start: np.ndarray, pose: np.ndarray
              ) -> tuple[list[np.ndarray], list[float]]:
        """Points and speeds from ``tip`` over the block down to ``start``."""
        cfg = self.cfg
        zs = self.ground + cfg.safe_height
        pts, sp = [tip], []
        if tip[2] < zs - 1e-3:
            a = tip.copy()
            if self.tip_clearance(tip[:2], pose) < cfg.retreat:
                # leave the contact sideways first, so lifting does not drag the block
                n = self.shape.outward(to_body(tip[:2], pose)) @ rot2(pose[2]).T
                a[:2] = tip[:2] + n * cfg.retreat
                pts.append(a.copy())
                sp.append(cfg.travel_speed)
            a[2] = zs
            pts.append(a)
            sp.append(cfg.vertical_speed)
        pts.append(np.array([start[0], start[1], zs]))
        sp.append(cfg.air_speed)
        pts.append(start)
        sp.append(cfg.vertical_speed)
        return pts, sp

    def _park(self, now: float, pose: np.ndarray, tip: np.ndarray, hold: float = 0.0) -> Path:
        """Back away from the block and wait there (after success, or with nothing to do)."""
        cfg = self.cfg
        pts, sp = [tip], []
        if self.tip_clearance(tip[:2], pose) < cfg.retreat:
            n = self.shape.outward(to_body(tip[:2], pose)) @ rot2(pose[2]).T
            b = tip.copy()
            b[:2] = tip[:2] + n * (cfg.retreat + 0.01)
            pts.append(b)
            sp.append(cfg.push_speed)
        p = make_path(now, pts, sp, "park")
        # hold the last point for a while before re-planning
        return Path(np.append(p.t, p.t[-1] + max(hold, 0.25)), np.vstack([p.p, p.p[-1]]), "park")


class GoalHold:
    """The expert's success rule over one episode: the block within tolerance of the goal with
    the pusher clear of it (2 mm), held for ``cfg.settle_s`` of sim time (``frac`` < 1: within
    that fraction of the tolerances)."""

    def __init__(self, expert: PushTExpert, frac: float = 1.0):
        self.expert, self.frac = expert, float(frac)
        self.since: float | None = None  # sim time the block has been held at the goal since

    def update(self, sim_time: float, tip_xy: np.ndarray, pose: np.ndarray) -> bool:
        """Feed one state; True once the rule has held for ``settle_s``."""
        e = self.expert
        if e.within(pose, self.frac) and e.tip_clearance(tip_xy, pose) > 0.002:
            self.since = sim_time if self.since is None else self.since
            return sim_time - self.since >= e.cfg.settle_s
        self.since = None
        return False
