"""Expert demonstrations over Zenoh: N episodes from seeded random starts, one recording each.

Or one episode from each saved start state of the twin (``twind serve --start-from
STATES``, e.g. the states where a policy got stuck in ``twind eval --save-failures``):
the paper's offline augmentation, the expert demonstrating exactly where the policy fails.

Between episodes the twin (and the lab, when one is attached) is reset to the next
start. With nothing physical attached (no lab, no follower) the robot is teleported
home with the block; otherwise a teleport would make the real or lab robot jump, so
the tip lifts clear of the table and the arm moves home along a slow joint-space
trajectory first, and only the block is teleported, in the lab before the twin (the
twin's visual correction would otherwise pull its block back to the lab's).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from realissim.policy.driver import TipDriver
from realissim.policy.expert import TICK_DT, ExpertConfig, PushTExpert
from realissim.policy.starts import random_starts
from realissim.protocol import BodyPose, ResetRequest, SceneDescription, Trajectory
from realissim.protocol.poses import quat_from_yaw, yaw_from_quat

from .client import TwinLink, run_expert

LIFT_HEIGHT = 0.10  # m above the table: clear of the block (0.025 m) on the way home
HOME_SPEED = 0.6  # rad/s of the fastest joint on the way home (Franka allows >= 2.1)


class EpisodeError(RuntimeError):
    """An episode could not be set up (a refused reset or recording): the run stops."""


def attached(link: TwinLink, role: str, timeout: float = 1.0) -> bool:
    """Whether a client of ``role`` (lab, follower) holds a liveliness token on this twin."""
    key = f"{link.keys.root}/alive/{role}/*"
    return any(r.ok is not None for r in link.session.liveliness().get(key, timeout=timeout))


def _home_waypoints(q_from: np.ndarray, q_home: np.ndarray, n: int = 60
                    ) -> tuple[np.ndarray, float]:
    """A smooth (smoothstep) joint-space move and its duration at HOME_SPEED."""
    d = float(np.max(np.abs(q_home - q_from)))
    horizon = max(0.5, 1.5 * d / HOME_SPEED)  # smoothstep peaks at 1.5 x the mean speed
    s = np.linspace(1.0 / n, 1.0, n)
    s = s * s * (3 - 2 * s)
    w = np.column_stack([q_from + s[:, None] * (q_home - q_from), np.linspace(1.0 / n, 1, n)])
    return w, horizon


def move_home(link: TwinLink, driver: TipDriver, q_home: np.ndarray, ground_z: float,
              timeout: float = 60.0) -> int:
    """Lift the tip straight up, then move the arm to ``q_home``; returns the seq reached."""
    st = link.wait_state()
    tip = driver.ik.tip(st.q_des)
    z_to = ground_z + LIFT_HEIGHT
    if tip[2] < z_to - 1e-3:
        n = max(2, int(math.ceil((z_to - tip[2]) / 0.05 / TICK_DT)))  # 5 cm/s up
        tips = np.column_stack([np.tile(tip[:2], (n, 1)), np.linspace(tip[2], z_to, n + 1)[1:]])
        st = _follow(link, driver.trajectory(st.q_des, tips, st.seq, "home-lift"), timeout)
    w, horizon = _home_waypoints(np.asarray(st.q_des, np.float64), np.asarray(q_home))
    st = _follow(link, Trajectory(w, horizon, state_seq=st.seq, id=f"home-{st.seq}"), timeout)
    return st.seq


def _follow(link: TwinLink, traj: Trajectory, timeout: float):
    """Send ``traj`` and wait (sim time) until the twin has run through it."""
    st0 = link.wait_state()
    link.send(traj)
    end = time.monotonic() + timeout
    st = st0
    while st.sim_time < st0.sim_time + traj.horizon + 0.2:
        if time.monotonic() > end:
            raise EpisodeError(f"the twin did not run trajectory {traj.id} within {timeout} s")
        st = link.wait_state(timeout=timeout, after_seq=st.seq)
    return st


def saved_starts(link: TwinLink) -> int:
    """How many start states the twin can return to (its ``info`` answer's ``starts``)."""
    ans = link.query(link.keys.info, None).result(link.query_timeout + 1)
    if not ans.get("ok"):
        raise EpisodeError(f"the twin's info query failed: {ans.get('reason')}")
    return int(ans.get("starts", 0) or 0)


def reset_to_saved(link: TwinLink, k: int) -> int:
    """Return the twin to its saved start state ``k``; returns the last seq before it."""
    ans = link.query(link.keys.ctl_reset, ResetRequest(start=k)).result(link.query_timeout + 1)
    if not ans.get("ok"):
        raise EpisodeError(f"the twin refused start state {k}: {ans.get('reason')}")
    return int(ans.get("seq", -1))


def _planar(st, body: str) -> np.ndarray:
    """(x, y, yaw rad) of ``body`` in a state message."""
    i = st.bodies.names.index(body)
    return np.array([st.bodies.pos[i, 0], st.bodies.pos[i, 1], yaw_from_quat(st.bodies.quat[i])])


def reset_to(link: TwinLink, body: str, start: np.ndarray, q_home: np.ndarray,
             teleport_robot: bool, lab: bool, z: float = 0.0) -> int:
    """Put ``body`` at ``start`` (lab first, then twin); returns the last seq before it."""
    pose = BodyPose(np.array([start[0], start[1], z]), quat_from_yaw(float(start[2])))
    if lab:
        ans = link.query(link.keys.lab_reset, ResetRequest(bodies={body: pose})).result(
            link.query_timeout + 1)
        if not ans.get("ok"):
            raise EpisodeError(f"the lab refused the reset: {ans.get('reason')}")
    req = ResetRequest(bodies={body: pose}, q=np.asarray(q_home) if teleport_robot else None)
    ans = link.query(link.keys.ctl_reset, req).result(link.query_timeout + 1)
    if not ans.get("ok"):
        raise EpisodeError(f"the twin refused the reset: {ans.get('reason')}")
    return int(ans.get("seq", -1))


@dataclass
class EpisodeOutcome:
    """One recorded expert episode."""

    index: int
    start: tuple[float, float, float]  # x, y (m), yaw (deg)
    success: bool
    seconds: float  # twin sim time
    pos_err: float  # m, the twin's block at the end
    yaw_err_deg: float
    pushes: int
    recording: str  # the file on the twin's machine ("" if unknown)
    wall_s: float


@dataclass
class EpisodesReport:
    """What ``run_episodes`` did."""

    seed: int
    lab: bool
    teleported: bool
    episodes: list[EpisodeOutcome] = field(default_factory=list)

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    def to_dict(self) -> dict:
        """Plain types (the ``--json`` file)."""
        return {"seed": self.seed, "lab": self.lab, "teleported": self.teleported,
                "episodes": len(self.episodes), "successes": self.successes,
                "runs": [asdict(e) for e in self.episodes]}


def run_episodes(link: TwinLink, scene: SceneDescription, n: int | None, record_dir: str,
                 seed: int = 0, timeout: float = 60.0, rate: float = 30.0, m: int = 4,
                 config: ExpertConfig | None = None, lab: bool | None = None,
                 teleport_robot: bool | None = None, from_saved: bool = False,
                 out: Callable[[str], None] = print) -> EpisodesReport:
    """``n`` expert episodes, each recorded as its own MCAP file.

    From seeded random starts, or with ``from_saved`` from the twin's saved start states
    0..n-1 (all of them when ``n`` is None). ``lab`` / ``teleport_robot`` default to what
    is attached (a lab; no lab and no follower). A failed episode's recording is kept,
    marked failed (the trainer skips it).
    """
    if n is not None and n < 1:
        raise ValueError(f"episodes must be >= 1, got {n}")
    body = "tblock"
    b = scene.body(body)
    if b.goal is None:
        raise ValueError(f"the scene's {body} has no goal pose")
    goal = np.array([b.goal.pos[0], b.goal.pos[1], yaw_from_quat(b.goal.quat)])
    cfg = config or ExpertConfig()
    lab = attached(link, "lab") if lab is None else lab
    if teleport_robot is None:
        teleport_robot = not lab and not attached(link, "follower")
    q_home = np.asarray(scene.robot.q_init, np.float64)
    z = float(b.init.pos[2])
    report = EpisodesReport(seed, lab, teleport_robot)
    if from_saved:
        if lab or not teleport_robot:
            # a saved state puts the twin's robot where it was saved: the lab's or the
            # real robot would have to jump there
            raise EpisodeError("saved start states need a twin with nothing attached (no lab, "
                               "no follower): run `twind serve --start-from STATES --mode "
                               "offline` on its own")
        saved = saved_starts(link)
        if saved == 0:
            raise EpisodeError("the twin has no saved start states (start it with "
                               "`twind serve --start-from STATES`)")
        if n is not None and n > saved:
            raise EpisodeError(f"--episodes {n}: the twin has only {saved} saved start states")
        n = saved if n is None else n
        out(f"{n} expert episodes from the twin's saved start states, seed {seed}")

        def begin(i: int) -> np.ndarray:
            after = reset_to_saved(link, i)
            return _planar(link.wait_state(after_seq=after), body)
    else:
        if n is None:
            raise ValueError("episodes from random starts need a count")
        starts = random_starts(n, seed, goal, rho=cfg.rho)
        out(f"{n} expert episodes, seed {seed}, {'with' if lab else 'no'} lab, robot "
            f"{'teleported' if teleport_robot else 'driven'} home between episodes")
        driver0 = TipDriver(PushTExpert(scene, body, config=cfg, seed=seed).ik)

        def begin(i: int) -> np.ndarray:
            if not teleport_robot:
                move_home(link, driver0, q_home, scene.ground.z)
            link.wait_state(after_seq=reset_to(link, body, starts[i], q_home, teleport_robot,
                                               lab, z))
            return starts[i]
    for i in range(n):
        t_wall = time.monotonic()
        start = begin(i)  # the block's (x, y, yaw) where the episode begins
        what = f"saved start {i}" if from_saved else f"expert episode {i} seed {seed}"
        ans = link.record("start", note=what,
                          path=record_dir).result(link.query_timeout + 1)
        if not ans.get("ok"):
            raise EpisodeError(f"ctl/record start refused: {ans.get('reason')}")
        # the recording begins at the twin's next tick: the episode starts after it
        expert = PushTExpert(scene, body, config=cfg, seed=seed * 1000 + i)
        st = link.wait_state(after_seq=link.wait_state().seq)
        r = run_expert(link, expert, TipDriver(expert.ik), rate, m, timeout, after_seq=st.seq - 1)
        ans = link.record("stop", success=r.success,
                          note="" if r.success else "expert failed").result(
            link.query_timeout + 1)
        path = str(ans.get("path", "")) if ans.get("ok") else ""
        e = EpisodeOutcome(i, (float(start[0]), float(start[1]), math.degrees(start[2])),
                           r.success, r.seconds, r.pos_err, r.yaw_err_deg, r.pushes, path,
                           time.monotonic() - t_wall)
        report.episodes.append(e)
        out(f"episode {i + 1}/{n}: start ({e.start[0]:.3f}, {e.start[1]:+.3f}, "
            f"{e.start[2]:+6.1f} deg) {'success' if e.success else 'FAILED '} after "
            f"{e.seconds:5.1f} s sim, {e.wall_s:5.1f} s wall, error {1e3 * e.pos_err:.1f} mm / "
            f"{e.yaw_err_deg:.1f} deg  ({report.successes}/{i + 1} so far)")
    return report
