"""The scripted expert evaluated offline, in-process, on the daemon's side (``twind eval-expert``).

Each episode runs the expert of :mod:`realissim.policy.expert` against an offline
:class:`~.twin.Twin` of the scene from a random block pose, sending a command of
``m`` waypoints every ``period`` ticks as the Zenoh client does; the success rate
over the episodes is the expert's score.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from realissim.policy.driver import TipDriver
from realissim.policy.expert import TICK_DT, ExpertConfig, PushTExpert, body_pose
from realissim.policy.ik import PlanarIK
from realissim.policy.pushing import pose_cost
from realissim.protocol.limits import Q_MAX, Q_MIN
from realissim.protocol.messages import BodyPose, ResetRequest
from realissim.protocol.poses import quat_from_yaw, yaw_from_quat

from .describe import describe_scene
from .scene import Scene, SceneError, load_scene
from .twin import Twin


@dataclass
class EpisodeResult:
    """How one expert episode went."""

    start: tuple[float, float, float]  # x, y, yaw (rad)
    seed: int
    success: bool
    sim_time: float  # time to success, or the time the episode ran
    pos_err: float  # final, m
    yaw_err_deg: float  # final
    pushes: int
    lifts: int
    ticks: int
    wall_s: float
    max_q_excess: float  # largest joint excursion past the Franka limits (0 = none)
    tip_z_range: tuple[float, float]  # measured tip height range while pushing the block
    overlap_ticks: int  # ticks with the pusher > 3 mm inside the block's spheres (never wanted)
    descents_onto_block: int  # commanded tip descents over the block's footprint (never wanted)


@dataclass
class EvalReport:
    """Success rate of the expert over random starts."""

    n: int
    successes: int
    success_rate: float
    mean_time_success: float
    wall_s: float
    episodes: list[EpisodeResult] = field(default_factory=list)

    def summary(self) -> str:
        """One line for logs."""
        return (f"expert: {self.successes}/{self.n} successes ({100 * self.success_rate:.0f} %), "
                f"mean sim time to success {self.mean_time_success:.1f} s, "
                f"wall {self.wall_s:.1f} s")


def _as_pose(start: np.ndarray | tuple | BodyPose) -> np.ndarray:
    if isinstance(start, BodyPose):
        return np.array([start.pos[0], start.pos[1], yaw_from_quat(start.quat)])
    a = np.asarray(start, np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"start pose must be (x, y, yaw rad), got {start!r}")
    return a


def run_expert_offline(scene: Scene, start_pose, seed: int = 0, max_sim_s: float = 60.0,
                       body: str = "tblock", config: ExpertConfig | None = None,
                       period: int = 2, m: int = 2, ik: PlanarIK | None = None
                       ) -> EpisodeResult:
    """One episode: the expert drives an offline in-process Twin from ``start_pose``.

    ``start_pose`` is (x, y, yaw rad) of the block; the robot starts at the
    scene's q_init. A command of ``m`` waypoints is sent every ``period`` ticks,
    as the Zenoh client does. Stops at success (held for ``settle_s``) or at
    ``max_sim_s`` of sim time.
    """
    if period < 2:
        # the twin starts a new trajectory from the q' it holds: commands every tick
        # would never advance it
        raise ValueError("period must be >= 2 ticks")
    t_wall = time.perf_counter()
    pose0 = _as_pose(start_pose)
    twin = Twin(scene, mode="offline")
    desc = describe_scene(scene)
    z0 = float(scene.body(body).init.pos[2])
    twin.apply_reset(ResetRequest(bodies={body: BodyPose(np.array([pose0[0], pose0[1], z0]),
                                                         quat_from_yaw(pose0[2]))},
                                  q=scene.robot.q_init.copy()))
    expert = PushTExpert(desc, body, ik=ik, config=config, seed=seed)
    driver = TipDriver(expert.ik, TICK_DT)
    out = twin.tick({})
    hold = expert.holding()
    success = False
    q_excess, overlap = 0.0, 0
    zlo, zhi = np.inf, -np.inf
    ticks = 0
    pose = pose0
    descents = 0
    last_z = float(out.state.ee_pos[2])
    tick_z = last_z  # the tip's height one tick ago
    top = scene.ground.z + float(np.max(expert.spheres[:, 2] + expert.radii))
    while True:
        st = out.state
        pose = body_pose(st, body)
        q_excess = max(q_excess, float(np.max(np.maximum(st.q - Q_MAX, Q_MIN - st.q))))
        ee = st.ee_pos
        pen = expert.penetration(ee, pose)
        if pen > 0.003:  # deeper than the soft contacts ever go: the pusher is in the block
            overlap += 1
        # touching and not lifting or descending: the pushing height is what matters (a
        # pusher lifting off beside the block's flat wall touches it on the way up)
        if pen > -0.002 and abs(ee[2] - tick_z) < 2e-4:
            zlo, zhi = min(zlo, ee[2]), max(zhi, ee[2])
        tick_z = float(ee[2])
        if hold.update(st.sim_time, ee[:2], pose):
            success = True
            break
        if st.sim_time >= max_sim_s:
            break
        if ticks % period == 0:
            tips = expert.tips(st, m)
            # a commanded descent with the pusher over the block's footprint, below the
            # height where it would land on it: the expert must never do this
            z_prev = np.concatenate([[last_z], tips[:-1, 2]])
            for tp, zp in zip(tips, z_prev):
                if (tp[2] < zp - 1e-6 and tp[2] < top + 0.01
                        and expert.tip_clearance(tp[:2], pose) < 0.0):
                    descents += 1
            last_z = float(tips[-1, 2])
            twin.apply_trajectory(driver.trajectory(st.q_des, tips, st.seq, "expert"))
        out = twin.tick({})
        ticks += 1
    dp, dy = expert.errors(pose)
    t_end = hold.since if success else out.state.sim_time
    return EpisodeResult((float(pose0[0]), float(pose0[1]), float(pose0[2])), seed, success,
                         float(t_end), dp, math.degrees(dy), expert.pushes, expert.lifts, ticks,
                         time.perf_counter() - t_wall, max(q_excess, 0.0),
                         (float(zlo), float(zhi)), overlap, descents)


def random_start(rng: np.random.Generator, goal: np.ndarray, x: tuple = (0.40, 0.70),
                 y: tuple = (-0.25, 0.25), min_cost: float = 0.04, rho: float = 0.115
                 ) -> np.ndarray:
    """A random block pose (x, y, yaw) on the table, not trivially close to ``goal``."""
    for _ in range(1000):
        p = np.array([rng.uniform(*x), rng.uniform(*y), rng.uniform(-math.pi, math.pi)])
        if float(pose_cost(p, goal, rho)) > min_cost:
            return p
    raise RuntimeError("no start pose far enough from the goal")


def evaluate(n: int = 20, seed: int = 0, scene: Scene | None = None, max_sim_s: float = 60.0,
             config: ExpertConfig | None = None, verbose: bool = False) -> EvalReport:
    """Run the expert offline from ``n`` random starts and report its success rate."""
    scene = scene or load_scene("pusht")
    cfg = config or ExpertConfig()
    b = scene.body("tblock")
    if b.goal is None:
        raise ValueError("the scene's tblock has no goal_pose")
    goal = np.array([b.goal.pos[0], b.goal.pos[1], yaw_from_quat(b.goal.quat)])
    rng = np.random.default_rng(seed)
    ik = PlanarIK.from_scene(describe_scene(scene), height=cfg.push_height)
    t0 = time.perf_counter()
    eps = []
    for i in range(n):
        start = random_start(rng, goal)
        r = run_expert_offline(scene, start, seed + i, max_sim_s, config=cfg, ik=ik)
        eps.append(r)
        if verbose:
            print(f"  {i:3d} start ({start[0]:.3f}, {start[1]:+.3f}, "
                  f"{math.degrees(start[2]):+6.1f} deg): "
                  f"{'ok  ' if r.success else 'FAIL'} t={r.sim_time:5.1f} s "
                  f"err {1e3 * r.pos_err:5.1f} mm {r.yaw_err_deg:5.1f} deg, "
                  f"{r.pushes} pushes, {r.lifts} lifts, wall {r.wall_s:.1f} s", flush=True)
    ok = [e for e in eps if e.success]
    return EvalReport(n, len(ok), len(ok) / max(n, 1),
                      float(np.mean([e.sim_time for e in ok])) if ok else float("nan"),
                      time.perf_counter() - t0, eps)


def cmd_eval_expert(args) -> int:
    """``twind eval-expert``: print the success rate (and write ``--json``)."""
    if args.episodes < 1 or not args.timeout > 0:
        print("twind eval-expert: --episodes must be >= 1 and --timeout > 0", file=sys.stderr)
        return 2
    try:
        scene = load_scene(args.scene)
    except SceneError as e:
        print(f"twind eval-expert: {e}", file=sys.stderr)
        return 2
    rep = evaluate(args.episodes, seed=args.seed, scene=scene, max_sim_s=args.timeout,
                   verbose=True)
    print(rep.summary())
    if args.json:
        with open(args.json, "w") as f:
            json.dump({**{k: v for k, v in asdict(rep).items() if k != "episodes"},
                       "episodes": [asdict(e) for e in rep.episodes]}, f, indent=2, default=float)
    return 0
