"""Offline evaluation: many episodes of a policy on N worlds of the batched core, no Zenoh.

The same core, trajectory following and model as the daemon: episodes start from
given block poses, a policy is asked for a chunk every ``period`` ticks per world
(one call for all worlds), and each episode ends when it succeeds (held), when the
policy's own progress passes ``stop_progress``, or at ``max_sim_s``. As on the robot,
where the runner stops asking but the twin runs the chunk it was sent to its end, a
world whose progress passed is no longer asked and is scored once that chunk is done
and ``settle_s`` has passed (``EvalConfig.finish_chunk``). With ``latency_s`` a chunk
starts that long after its state, as a runner's chunks reach the twin (``EvalConfig``
says how; from one tick on an array policy decides while the device steps). On mujoco-warp
each tick is launched before the host's bookkeeping of the last one wherever no decision
made now changes it (``EvalConfig.pipeline``: the host reads a snapshot the device copied
in stream order), so the GPU does not wait for numpy between ticks. Outcomes are
scored two ways (the paper's): the policy's progress and the ground truth (block
within ``pos_tol``/``yaw_tol`` of its goal). States where an episode got stuck are
kept as exact world states, to be saved as start states of later runs.

Image policies (a ``camera`` attribute, e.g. ``CFMBatchPolicy`` of a wrist or static
checkpoint) get that camera's view of every world from one multi-world rasterizer call
per decision (``batch_views.BatchCameraRenderer``: the daemon's Gaussians and
rasterizer); all worlds of the batch are rendered, active or not, so the call keeps
one shape, and policies of one camera in a batch share the render.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from functools import partial
from typing import Protocol

import numpy as np

from realissim.policy.base import STOP_PROGRESS, ArrayPolicy, Chunk, GroupPolicy, Policy
from realissim.protocol.messages import BodyState, State, skip_due
from realissim.protocol.poses import quat_from_yaw, yaw_from_quat

from .core import Control, TwinModel, TwinState, make_state, step
from .core.state import Observation
from .trajectory import TrajectoryPoints


@dataclass(frozen=True)
class Episode:
    """One episode to run: a start pose of the block and a seed."""

    start: int  # index into the start list
    repeat: int
    seed: int
    pose: tuple[float, float, float]  # x, y, yaw (rad)
    # an exact state row to start from instead (a saved failure state: the arm, block and
    # velocities exactly as saved, its clock set to 0); ``pose`` is then its block's pose
    state: np.ndarray | None = None


@dataclass
class Outcome:
    """How one episode ended."""

    start: int
    repeat: int
    seed: int
    success: bool  # ground truth: within tolerance of the goal (held for settle_s; at the
    # policy's stop with score_at_stop)
    progress_success: bool  # the policy's own progress passed stop_progress (and held)
    sim_time: float
    pos_err: float  # m, at the end
    yaw_err_deg: float
    max_progress: float
    stuck: bool  # no improvement for stuck_s while far from the goal


@dataclass
class EvalConfig:
    """Episode limits and success criteria."""

    body: str = "tblock"
    max_sim_s: float = 30.0
    pos_tol: float = 0.01
    yaw_tol_deg: float = 5.0
    settle_s: float = 0.3
    stop_progress: float = STOP_PROGRESS
    # the policy's progress must stay above stop_progress this long (sim s) before a world
    # stops asking (0: the paper's, the first tick above); one chunk's progress is a noisy
    # guess, a second decision that agrees is not
    stop_hold_s: float = 0.0
    # True: an episode ends once the policy has stopped (its last chunk run out, settled) or
    # at max_sim_s, and success is the pose then, as the deployed runner is scored against
    # the lab; False: it also ends, a success, as soon as the block has been held at the goal
    score_at_stop: bool = False
    stuck_s: float = 8.0  # no improvement of the pose error for this long = stuck
    stuck_far: float = 0.02  # ... while farther than this (m, pose cost) from the goal
    # after progress passed: run the last chunk out and settle before scoring (the robot
    # does); False scores at the tick progress passed
    finish_chunk: bool = True
    # also keep the end state of every episode that stopped on its progress off the goal
    # ("short": the last centimetres a demonstration from there teaches)
    save_short: bool = False
    # a chunk starts this long (sim s) after the state it was computed from, with the
    # waypoints already due dropped, as a runner's chunks reach the twin (0: at once)
    latency_s: float = 0.0
    # with latency_s of a tick or more, array policies decide while the device steps the
    # tick (the same outcomes as deciding first; False: decide first, the baseline)
    overlap: bool = True
    # launch each tick before the host's bookkeeping of the last one (it reads a snapshot)
    # wherever nothing decided now changes the tick: the same outcomes, the device never
    # waits for the host there. None: where the backend's snapshots are copies (mujoco-warp)
    pipeline: bool | None = None


@dataclass
class EvalResult:
    """Outcomes of all episodes and the states where some got stuck (or stopped short)."""

    outcomes: list[Outcome]
    wall_s: float
    sim_s: float  # simulated seconds summed over episodes
    world_ticks: int
    failures: list[np.ndarray] = field(default_factory=list)  # exact state rows
    failure_info: list[dict] = field(default_factory=list)

    def summary(self, z: float = 1.96) -> dict:
        """Success rates with Wilson intervals, overall and per start."""
        out = {"episodes": len(self.outcomes), "wall_s": self.wall_s,
               "x_realtime": self.sim_s / max(self.wall_s, 1e-9),
               "world_ticks_per_s": self.world_ticks / max(self.wall_s, 1e-9)}
        for key in ("success", "progress_success"):
            k = sum(getattr(o, key) for o in self.outcomes)
            out[key] = {"k": k, "n": len(self.outcomes), "rate": k / max(len(self.outcomes), 1),
                        "wilson95": wilson(k, len(self.outcomes), z)}
        per: dict[int, list[Outcome]] = {}
        for o in self.outcomes:
            per.setdefault(o.start, []).append(o)
        out["per_start"] = {s: {"k": sum(o.success for o in os_), "n": len(os_),
                                "k_progress": sum(o.progress_success for o in os_)}
                            for s, os_ in sorted(per.items())}
        return out

    def to_json(self) -> dict:
        """Everything as plain JSON types."""
        return {"summary": self.summary(), "outcomes": [asdict(o) for o in self.outcomes],
                "failures": self.failure_info}


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k`` of ``n``."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def episodes_for(starts: Sequence[Sequence[float]], repeats: int, seed: int = 0) -> list[Episode]:
    """``repeats`` episodes of each start pose, seeded ``seed + index``."""
    eps = []
    for r in range(repeats):
        for i, p in enumerate(starts):
            x, y, yaw = (float(v) for v in p)
            eps.append(Episode(i, r, seed + r * len(starts) + i, (x, y, yaw)))
    return eps


def episodes_from_states(model: TwinModel, rows: np.ndarray, seed: int = 0,
                         body: str = "tblock") -> list[Episode]:
    """One episode from each exact state row (``TwinState.get_exact`` layout), seeded
    ``seed + index``; each one's ``pose`` is its block's."""
    qa = 1 + int(model.idx.body_qpos[model.body_index(body)])
    out = []
    for i, row in enumerate(np.atleast_2d(np.asarray(rows, np.float64))):
        pose = (float(row[qa]), float(row[qa + 1]), float(yaw_from_quat(row[qa + 3:qa + 7])))
        out.append(Episode(i, 0, seed + i, pose, row.copy()))
    return out


def world_state(model: TwinModel, st: TwinState, obs, pts, w: int) -> State:
    """The ``State`` message world ``w`` would publish (what policies see)."""
    return State(int(st.seq[w]), float(obs.time[w]), 0.0, "offline", obs.q[w], obs.qd[w],
                 pts.q_des[w], BodyState(list(model.body_names), obs.body_pos[w],
                                         obs.body_quat[w], obs.body_linvel[w],
                                         obs.body_angvel[w]),
                 obs.ee_pos[w], st.traj.ids[w], int(pts.index[w]), float(pts.progress[w]),
                 bool(pts.done[w]))


class _Progress:
    """A one-line progress bar on stderr (episodes done / total, rate)."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled, self.t0, self.done = total, enabled, time.perf_counter(), 0

    def update(self, n: int) -> None:
        self.done += n
        if self.enabled:
            dt = time.perf_counter() - self.t0
            bar = "#" * int(30 * self.done / max(self.total, 1))
            print(f"\r  [{bar:<30}] {self.done}/{self.total} episodes, {dt:6.1f} s",
                  end="" if self.done < self.total else "\n", file=sys.stderr, flush=True)


class EpisodeObserver(Protocol):
    """Sees every tick of every running episode (e.g. ``collect.DemoWriter`` records them)."""

    def begin(self, episodes: Sequence[Episode]) -> None:
        """A batch starts: world w runs ``episodes[w]``."""

    def tick(self, st: TwinState, obs: Observation, pts: TrajectoryPoints,
             worlds: np.ndarray) -> None:
        """The worlds ``worlds`` (running at this tick, ending ones included) now, before
        the tick's step; ``pts`` is the q' each was driven by in the tick before."""

    def chunk(self, worlds: np.ndarray, waypoints: np.ndarray, horizon: float,
              ident: str) -> None:
        """Trajectories that start now in ``worlds`` (waypoints (k, m, 8))."""

    def end(self, world: int, outcome: Outcome) -> None:
        """World ``world``'s episode ended (after its last ``tick``)."""


def evaluate(model: TwinModel, policy: Policy | ArrayPolicy, episodes: Sequence[Episode],
             nworld: int = 8, config: EvalConfig | None = None, progress: bool = False,
             on_batch: Callable[[int, int], None] | None = None,
             observer: EpisodeObserver | None = None) -> EvalResult:
    """Run ``episodes`` in batches of ``nworld`` worlds with ``policy``; see the module doc."""
    return evaluate_sweep(model, [policy], episodes, nworld, config, progress, on_batch,
                          observer=observer)[0]


def evaluate_sweep(model: TwinModel, policies: Sequence[Policy | ArrayPolicy],
                   episodes: Sequence[Episode], nworld: int = 8,
                   config: EvalConfig | None = None, progress: bool = False,
                   on_batch: Callable[[int, int], None] | None = None,
                   stack: bool = True, observer: EpisodeObserver | None = None
                   ) -> list[EvalResult]:
    """Every policy on the same ``episodes``, all (policy, episode) pairs sharing the worlds.

    Batches of ``nworld`` worlds hold the pairs in order, so one batch may hold several
    policies (each asked only for its own worlds); ``observer`` sees every tick of every
    episode (``EpisodeObserver``). A world's episode does not depend on
    its neighbours, so results equal one ``evaluate`` per policy. Policies whose class
    offers ``stacked`` (same-shape checkpoints) are asked in one call per tick instead of
    one call each (``stack=False``: one by one). The run's wall time is shared out to the
    policies by their world-ticks.
    """
    cfg = config or EvalConfig()
    if nworld < 1:
        raise ValueError(f"nworld must be >= 1, got {nworld}")
    b = model.body_index(cfg.body)
    body = model.scene.bodies[b]
    if body.goal is None:
        raise ValueError(f"body {cfg.body!r} has no goal_pose in the scene")
    goal = np.array([*body.goal.pos[:2], yaw_from_quat(body.goal.quat)])
    jobs = [(p, ep) for p in range(len(policies)) for ep in episodes]
    outs: list[list[Outcome]] = [[] for _ in policies]
    fails: list[list[np.ndarray]] = [[] for _ in policies]
    finfo: list[list[dict]] = [[] for _ in policies]
    ticks = np.zeros(len(policies), np.int64)
    sims = np.zeros(len(policies))
    bar = _Progress(len(jobs), progress)
    t_wall = time.perf_counter()
    init = _Init(model, b, body.init.pos[2])
    renderers: dict[tuple[str, int], object] = {}  # image policies: per camera and batch size
    joint = _joint(policies) if stack else None
    st = None
    for j0 in range(0, len(jobs), nworld):
        batch = jobs[j0:j0 + nworld]
        if st is None or st.nworld != len(batch):
            st = make_state(model, len(batch))  # one per batch size: reused, reset exactly
        init.reset(st, [ep for _, ep in batch])
        r = _run_batch(model, st, policies, batch, cfg, b, goal, bar, renderers, joint,
                       observer)
        for w, (p, _) in enumerate(batch):
            outs[p].append(r.outcomes[w])
            ticks[p] += r.ticks[w]
            sims[p] += r.outcomes[w].sim_time
        for w, row, info in r.failures:
            fails[batch[w][0]].append(row)
            finfo[batch[w][0]].append(info)
        if on_batch is not None:
            on_batch(j0 + len(batch), len(jobs))
    wall = time.perf_counter() - t_wall
    share = ticks / max(int(ticks.sum()), 1)
    return [EvalResult(outs[p], wall * float(share[p]), float(sims[p]), int(ticks[p]),
                       fails[p], finfo[p]) for p in range(len(policies))]


class _Init:
    """Start states of episodes as exact state rows: one vectorised write per batch."""

    def __init__(self, model: TwinModel, body: int, z: float):
        # the C engine's fresh world gives the row on every backend (same layout; a GPU
        # backend casts it to float32 as its own initial state is)
        self.row = make_state(model, 1, backend="mujoco").physics.get_exact()[0]
        m = model.mjm
        self.q0 = model.scene.robot.q_init
        self.qpos = 1 + np.asarray(model.idx.body_qpos[body])  # time comes first in the row
        self.arm_qpos = 1 + np.asarray(model.idx.arm_qpos)
        self.qvel = slice(1 + m.nq, 1 + m.nq + m.nv)
        self.act = slice(1 + m.nq + m.nv, 1 + m.nq + m.nv + m.na)
        self.warm = slice(1 + m.nq + m.nv + m.na, 1 + m.nq + 2 * m.nv + m.na)
        self.ctrl = slice(1 + m.nq + 2 * m.nv + m.na, 1 + m.nq + 2 * m.nv + m.na + m.nu)
        self.z = float(z)

    def reset(self, st: TwinState, episodes: Sequence[Episode]) -> None:
        """Every world of ``st`` at rest at the scene's initial state with the block at its
        episode's pose, or at its episode's exact state."""
        poses = [ep.pose for ep in episodes]
        rows = np.tile(self.row, (len(poses), 1))
        rows[:, 0] = 0.0
        rows[:, self.qvel] = rows[:, self.act] = rows[:, self.warm] = 0.0
        rows[:, self.ctrl] = self.q0
        xyyaw = np.asarray(poses, np.float64).reshape(len(poses), 3)
        rows[:, self.qpos:self.qpos + 2] = xyyaw[:, :2]
        rows[:, self.qpos + 2] = self.z
        unit = [(q := quat_from_yaw(float(yaw))) / np.linalg.norm(q) for yaw in xyyaw[:, 2]]
        rows[:, self.qpos + 3:self.qpos + 7] = unit  # normalised as set_state does
        exact = [k for k, ep in enumerate(episodes) if ep.state is not None]
        for k in exact:
            rows[k] = episodes[k].state
            rows[k, 0] = 0.0
        worlds = np.arange(len(poses))
        st.physics.set_exact(worlds, rows)
        st.traj.hold(worlds, self.q0)
        for k in exact:  # the arm holds where it was saved (as save_failures leaves it)
            st.traj.hold(k, rows[k, self.arm_qpos])
        st.seq[:] = 0


@dataclass
class _BatchResult:
    outcomes: list[Outcome]
    ticks: np.ndarray  # world-ticks per world
    failures: list[tuple[int, np.ndarray, dict]]


def _groups(batch) -> list[tuple[int, slice]]:
    """Contiguous runs of one policy in a batch: (policy index, world slice)."""
    out, a = [], 0
    for w in range(1, len(batch) + 1):
        if w == len(batch) or batch[w][0] != batch[a][0]:
            out.append((batch[a][0], slice(a, w)))
            a = w
    return out


def _joint(policies: Sequence) -> GroupPolicy | None:
    """One actor for all the policies, where their class can stack them (else None)."""
    make = getattr(type(policies[0]), "stacked", None) if len(policies) > 1 else None
    return make(policies) if make is not None else None


def _run_batch(model: TwinModel, st: TwinState, policies: Sequence[Policy], batch,
               cfg: EvalConfig, b: int, goal: np.ndarray, bar: _Progress,
               renderers: dict, joint: GroupPolicy | None = None,
               observer: EpisodeObserver | None = None) -> _BatchResult:
    """Step one batch of worlds until every episode has ended."""
    n = len(batch)
    eps = [ep for _, ep in batch]
    if observer is not None:
        observer.begin(eps)
    rho = 0.115  # m per rad: the pose cost weighs 1 rad like 11.5 cm (PushT's block size)
    ticks_max = int(math.ceil(cfg.max_sim_s / model.dt))
    settle = int(math.ceil(cfg.settle_s / model.dt))
    stuck_ticks = int(math.ceil(cfg.stuck_s / model.dt))
    groups = _groups(batch)
    for p, sl in groups:
        policies[p].reset(sl.stop - sl.start, [ep.seed for ep in eps[sl]])
    periods = [max(1, int(policies[p].period)) for p, _ in groups]
    yaw_tol = math.radians(cfg.yaw_tol_deg)
    active = np.ones(n, bool)
    held = np.zeros(n, np.int64)
    best = np.full(n, np.inf)
    best_tick = np.zeros(n, np.int64)
    max_prog = np.zeros(n)
    hold_ticks = int(round(cfg.stop_hold_s / model.dt))
    above = np.zeros(n, np.int64)  # ticks in a row the progress in force passed the stop
    passed = np.zeros(n, bool)  # the world's progress passed (and held): it stops asking
    finished = np.full(n, -1, np.int64)  # tick the last chunk ended after progress passed
    stuck = np.zeros(n, bool)
    wticks = np.zeros(n, np.int64)
    ended: list[Outcome | None] = [None] * n
    failures = []
    pts = st.traj.at(st.times())  # the q' in force before the first tick
    delay = _Delay(cfg.latency_s, model.dt, observer)
    snap = st.physics.snapshot()  # the worlds at this iteration's tick
    pipeline = snap.copies if cfg.pipeline is None else cfg.pipeline
    if pipeline and not snap.copies:
        raise ValueError(f"pipeline needs a backend whose snapshots are copies (mujoco-warp); "
                         f"{st.physics.name} steps synchronously")
    array_policy = [hasattr(policies[p], "act_batch") for p, _ in groups]

    def advance(tick: int):
        delay.arrive(st, tick)
        return step(model, st, Control()), st.physics.snapshot()

    def failure_info(w: int, kind: str) -> dict:
        e = eps[w]
        return {"kind": kind, "start": e.start, "repeat": e.repeat, "seed": e.seed,
                "sim_time": float(ps.time[w]),
                "pose": [*ps.body_pos[w, b, :2].tolist(), float(yaw[w])], "cost": float(cost[w])}

    for tick in range(ticks_max + 1):
        due = [k for k, per in enumerate(periods) if tick % per == 0]
        # chunks decided now start a tick later at the earliest: the device steps this tick
        # while the policy decides (array policies: they read only obs, pts)
        overlap = bool(due and cfg.overlap and delay.ticks and all(array_policy[k] for k in due))
        stepped = pipeline and (overlap or not due)
        if stepped:  # nothing this iteration decides changes the tick: launch it first
            pts_next, snap_next = advance(tick)
        ps = snap.state()  # the full observation only when a policy asks
        bq = ps.body_quat[:, b]
        yaw = np.arctan2(2 * (bq[:, 0] * bq[:, 3] + bq[:, 1] * bq[:, 2]),
                         1 - 2 * (bq[:, 2] ** 2 + bq[:, 3] ** 2))
        dp = np.linalg.norm(ps.body_pos[:, b, :2] - goal[:2], axis=1)
        dy = np.abs((yaw - goal[2] + np.pi) % (2 * np.pi) - np.pi)
        within = (dp < cfg.pos_tol) & (dy < yaw_tol)
        held = np.where(within, held + 1, 0)
        cost = dp + rho * dy
        better = cost < best - 1e-3
        best = np.where(better, cost, best)
        best_tick = np.where(better, tick, best_tick)
        max_prog = np.maximum(max_prog, np.where(pts.index >= 0, pts.progress, 0.0))
        newly = active & ~stuck & (tick - best_tick >= stuck_ticks) & (cost > cfg.stuck_far)
        if newly.any():
            exact = snap.exact()
            for w in np.nonzero(newly)[0]:
                stuck[w] = True
                failures.append((int(w), exact[w].copy(), failure_info(w, "stuck")))
        if hold_ticks:
            now_above = (pts.index >= 0) & (pts.progress > cfg.stop_progress)
            above = np.where(now_above, above + 1, 0)
            passed |= above >= hold_ticks
        else:
            passed = max_prog > cfg.stop_progress
        if cfg.finish_chunk:
            finished = np.where(active & passed & pts.done & (finished < 0), tick, finished)
            scored = (finished >= 0) & (tick - finished >= settle)
        else:
            scored = passed
        ends = scored | (tick >= ticks_max)
        done = active & (ends if cfg.score_at_stop else ends | (held > settle))
        obs = None  # the full observation, once per tick at most
        if observer is not None:
            obs = st.observe(snap)
            observer.tick(st, obs, pts, np.nonzero(active)[0])
        if done.any():
            success = within if cfg.score_at_stop else (held > settle) | within
            short = done & passed & ~success if cfg.save_short else None
            exact = snap.exact() if short is not None and short.any() else None
            for w in np.nonzero(done)[0]:
                active[w] = False
                e = eps[w]
                ended[w] = Outcome(e.start, e.repeat, e.seed, bool(success[w]),
                                   bool(passed[w]), float(ps.time[w]),
                                   float(dp[w]), float(math.degrees(dy[w])),
                                   float(max_prog[w]), bool(stuck[w]))
                if exact is not None and short[w]:
                    failures.append((int(w), exact[w].copy(), failure_info(w, "short")))
                if observer is not None:
                    observer.end(int(w), ended[w])
            bar.update(int(done.sum()))
            if not active.any():
                break
        asked = []
        if due:
            asking = active & ~passed  # past its progress a world only runs its chunk out
            asked = [groups[k] for k in due if asking[groups[k][1]].any()]
        if asked:
            obs = obs or st.observe(snap)
            seen = pts
            if overlap and not stepped:
                pts_next, snap_next = advance(tick)
                stepped = True
            views: dict[str, np.ndarray] = {}  # this tick's render of each camera asked for
            if joint is not None and len(asked) > 1:
                # stacked members share one camera (if any) and one call
                images = _images(model, policies[asked[0][0]], obs, n, renderers, views)
                for worlds, waypoints, horizon in joint.act_groups(obs, seen, asking, asked,
                                                                   images):
                    delay.send(tick, worlds, waypoints, horizon)
                asked = []
            for p, sl in asked:
                images = _images(model, policies[p], obs, n, renderers, views)
                _ask(model, policies[p], st, obs, seen, asking, sl,
                     None if images is None else images[sl], partial(delay.send, tick))
        if not stepped:
            pts_next, snap_next = advance(tick)
        pts, snap = pts_next, snap_next
        if n > 1 and all((tick + 1) % per for per in periods) and not delay.due(tick + 1):
            # no policy call before the next tick: its q' is known now, so work it out
            # while a GPU backend computes this one (the trajectory keeps the result)
            st.traj.at(st.times())
        wticks += active
    return _BatchResult(ended, wticks, failures)


def _images(model: TwinModel, policy: Policy, obs, n: int, renderers: dict,
            views: dict) -> np.ndarray | None:
    """An image policy's camera view of all ``n`` worlds now (None: the policy takes none)."""
    cam = getattr(policy, "camera", None)
    if not cam:
        return None
    if cam not in views:
        if (cam, n) not in renderers:
            from .batch_views import BatchCameraRenderer, find_camera

            renderers[(cam, n)] = BatchCameraRenderer(model.scene, model.mjm, model.idx,
                                                      find_camera(model.scene, cam), n,
                                                      model.device)
        views[cam] = renderers[(cam, n)].render(obs.link_pos, obs.link_quat)
    return views[cam]


def _ask(model: TwinModel, policy: Policy, st: TwinState, obs, pts, active: np.ndarray,
         sl: slice, images: np.ndarray | None, send: Callable) -> None:
    """One policy call for the active worlds of slice ``sl``; its chunks go to ``send``
    (worlds, waypoints (k, m, 8), horizon, id)."""
    batched = getattr(policy, "act_batch", None)
    if batched is not None:
        # array policies (e.g. a network over all worlds) skip the per-world messages
        if images is not None:
            worlds, waypoints, horizon = batched(_slice(obs, sl), _slice(pts, sl), active[sl],
                                                 images=images)
        else:
            worlds, waypoints, horizon = batched(_slice(obs, sl), _slice(pts, sl), active[sl])
        send(np.asarray(worlds) + sl.start, waypoints, horizon)
        return
    states = [world_state(model, st, obs, pts, w) if active[w] else None
              for w in range(sl.start, sl.stop)]
    for k, c in enumerate(policy.act(states)):
        w = sl.start + k
        if c is not None and active[w]:
            send(np.array([w]), np.asarray(c.waypoints)[None], c.horizon, c.ident)


def _start(st: TwinState, worlds: np.ndarray, waypoints, horizon: float,
           ident: str = "policy") -> None:
    """Chunks for ``worlds`` that start now."""
    if len(worlds):
        st.traj.start_many(worlds, np.asarray(waypoints), float(horizon), st.times()[worlds],
                           ident)


class _Delay:
    """Chunks on their way to the twin: each starts ``latency_s`` after the state it came
    from (at the first tick after it would arrive), without the waypoints that fell due on
    the way (``skip_due``, as ``realissim-policy`` drops them)."""

    def __init__(self, latency_s: float, dt: float, observer: EpisodeObserver | None = None):
        self.observer = observer
        if latency_s < 0:
            raise ValueError(f"latency_s must be >= 0, got {latency_s}")
        self.ticks = int(math.ceil(latency_s / dt - 1e-9))  # the tick that first sees it
        self.elapsed = int(math.floor(latency_s / dt + 1e-9)) * dt  # when the runner sends
        self.pending: list[tuple[int, np.ndarray, np.ndarray, float, str]] = []

    def send(self, tick: int, worlds, waypoints, horizon: float, ident: str = "policy"
             ) -> None:
        """A chunk computed from the state of ``tick``."""
        w, horizon = skip_due(waypoints, horizon, self.elapsed)
        self.pending.append((tick + self.ticks, np.asarray(worlds), w, float(horizon), ident))

    def due(self, tick: int) -> bool:
        return any(t <= tick for t, *_ in self.pending)

    def arrive(self, st: TwinState, tick: int) -> None:
        """Start every chunk that has reached the twin by ``tick``, in the order sent."""
        if not self.pending:
            return
        keep = []
        for entry in self.pending:
            if entry[0] <= tick:
                _start(st, *entry[1:])
                if self.observer is not None and len(entry[1]):
                    self.observer.chunk(*entry[1:])
            else:
                keep.append(entry)
        self.pending = keep


def _slice(arrays, sl: slice):
    """A dataclass of per-world arrays cut to worlds ``sl`` (views, no copies)."""
    return type(arrays)(**{f.name: getattr(arrays, f.name)[sl] for f in fields(arrays)})


class HoldStill:
    """A policy that never moves the robot (its success rate must be 0)."""

    period = 30

    def reset(self, nworld: int, seeds: Sequence[int]) -> None:
        """Nothing to reset."""

    def act(self, states: Sequence[State | None]) -> list[Chunk | None]:
        """Hold the current q' in every active world."""
        out: list[Chunk | None] = []
        for s in states:
            if s is None:
                out.append(None)
                continue
            w = np.column_stack([np.tile(s.q_des, (32, 1)), np.zeros(32)])
            out.append(Chunk(w, 1.0, "hold"))
        return out


def save_failures(model: TwinModel, result: EvalResult, path) -> int:
    """Write the failure states as one multi-world state file (start states of later runs)."""
    if not result.failures:
        return 0
    st = make_state(model, len(result.failures))
    st.physics.set_exact(np.arange(len(result.failures)), np.array(result.failures))
    q = st.physics.state().q
    for w in range(st.nworld):
        st.traj.hold(w, q[w])  # the arm holds where it was, no trajectory
    st.save(path)
    return len(result.failures)
