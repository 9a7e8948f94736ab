"""The Zenoh side of teleop: newest twin state in, trajectories out, recording queries.

:class:`TwinLink` wraps one session; :func:`run_teleop` and :func:`run_expert`
are the two control loops (an input device or the scripted expert as the tip
source). Queries (``ctl/record``, ``ctl/reset``) that could block run on a worker
thread so that the 30 Hz loop never stalls on them.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from realissim.policy.driver import TipDriver
from realissim.policy.expert import TICK_DT, PushTExpert, body_pose
from realissim.policy.pushing import pose_cost
from realissim.protocol import (
    BodyPose,
    Keys,
    ProtocolError,
    RecordRequest,
    ResetRequest,
    SceneDescription,
    State,
    Trajectory,
    request,
)
from realissim.protocol.limits import Q_MAX, Q_MIN
from realissim.protocol.poses import quat_from_yaw

from .inputs import Command
from .teleop import TeleopController

log = logging.getLogger("realissim.teleop")


class TwinLink:
    """One twin seen through a Zenoh session."""

    def __init__(self, session, keys: Keys, query_timeout: float = 3.0):
        self.session, self.keys = session, keys
        self.query_timeout = query_timeout
        self._state: State | None = None
        self._lock = threading.Lock()
        self._new = threading.Condition(self._lock)
        self.bad_states = 0
        self.sub = session.declare_subscriber(keys.state, self._on_state)
        self.pub = session.declare_publisher(keys.cmd_trajectory)
        self.token = session.liveliness().declare_token(keys.alive("teleop", f"p{os.getpid()}"))
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="teleop-query")

    def _on_state(self, sample) -> None:
        try:
            st = State.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self.bad_states += 1
            log.warning("ignoring a bad state message: %s", e)
            return
        with self._new:
            self._state = st
            self._new.notify_all()

    def latest(self) -> State | None:
        """The newest state received, or None."""
        with self._lock:
            return self._state

    def wait_state(self, timeout: float = 10.0, after_seq: int = -1) -> State:
        """Block until a state newer than ``after_seq`` arrives."""
        end = time.monotonic() + timeout
        with self._new:
            while self._state is None or self._state.seq <= after_seq:
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no state on {self.keys.state} within {timeout} s "
                                       "(is twind running and reachable?)")
                self._new.wait(left)
            return self._state

    def scene(self, wait: float = 0.0) -> SceneDescription:
        """The scene the twin runs, from its ``scene`` queryable.

        Asks again for up to ``wait`` s while no twin answers (one starting up), then
        raises TimeoutError; a malformed or refused answer raises ProtocolError.
        """
        end = time.monotonic() + wait
        while True:
            try:
                ans = request(self.session, self.keys.scene, None, self.query_timeout)
                break
            except TimeoutError:
                if time.monotonic() >= end:
                    raise
                time.sleep(0.5)
        if not ans.get("ok", False):
            raise ProtocolError(f"scene: the twin refused: {ans.get('reason', '?')}")
        return SceneDescription.from_wire(ans)

    def send(self, traj: Trajectory) -> None:
        """Publish a trajectory command."""
        self.pub.put(traj.encode())

    def query(self, key: str, msg) -> Future:
        """Run a twin query on the worker thread; the future gives the answer map."""
        return self.pool.submit(request, self.session, key, msg, self.query_timeout)

    def record(self, action: str, success: bool | None = None, note: str = "",
               path: str = "", with_frames: bool = False) -> Future:
        """Ask the twin's ``ctl/record`` to start or stop a recording."""
        return self.query(self.keys.ctl_record,
                          RecordRequest(action, path, note, success, with_frames))

    def reset_block(self, body: str, pose: np.ndarray, q: np.ndarray | None = None) -> dict:
        """Teleport ``body`` to (x, y, yaw) (and the robot to ``q``); waits for the answer."""
        req = ResetRequest(bodies={body: BodyPose(np.array([pose[0], pose[1], 0.0]),
                                                  quat_from_yaw(float(pose[2])))},
                           q=None if q is None else np.asarray(q, np.float64))
        return self.query(self.keys.ctl_reset, req).result(self.query_timeout + 1)

    def close(self) -> None:
        """Undeclare everything (the caller closes the session)."""
        self.pool.shutdown(wait=False, cancel_futures=True)
        for d in (self.token, self.pub, self.sub):
            try:
                d.undeclare()
            except Exception:
                pass


def _report(what: str, fut: Future, out: Callable[[str], None]) -> None:
    def done(f: Future) -> None:
        try:
            ans = f.result()
        except Exception as e:  # timeouts, a twin without ctl/record: say so, keep going
            out(f"{what}: failed ({e})")
            return
        out(f"{what}: {'ok' if ans.get('ok') else 'refused'} "
            + ", ".join(f"{k}={v}" for k, v in ans.items() if k not in ("v", "ok")))
    fut.add_done_callback(done)


@dataclass
class LoopStats:
    """What a control loop did."""

    commands: int = 0
    max_q_excess: float = 0.0
    tip_z: tuple[float, float] = (math.inf, -math.inf)
    last: State | None = None


def run_teleop(link: TwinLink, source, driver: TipDriver, controller: TeleopController,
               rate: float = 30.0, m: int = 4, duration: float | None = None,
               out: Callable[[str], None] = print, record_dir: str = "",
               record_frames: bool = False) -> LoopStats:
    """Operator loop: poll ``source`` (anything with ``poll() -> Command``), send commands.

    Actions: ``record`` starts a recording on the twin (in ``record_dir`` on the
    twin's machine, or the twin's default folder; with the cameras' frames if
    ``record_frames``), ``stop`` ends it as a success,
    ``discard`` ends it marked failed (success false, note "discarded"). Ends on
    the ``quit`` action or after ``duration`` s.
    """
    period = 1.0 / rate
    stats = LoopStats()
    st = link.wait_state()
    controller.reset(driver.ik.tip(st.q_des))
    t_end = None if duration is None else time.monotonic() + duration
    recording = False
    next_t = time.monotonic()
    while t_end is None or time.monotonic() < t_end:
        st = link.latest()
        cmd: Command = source.poll()
        if "quit" in cmd.actions:
            if recording:
                _report("recording stop (quit, kept as failure)",
                        link.record("stop", success=False, note="teleop quit"), out)
            break
        for a in cmd.actions:
            if a == "record" and not recording:
                recording = True
                _report("recording start", link.record("start", note="teleop", path=record_dir,
                                                          with_frames=record_frames), out)
            elif a == "stop" and recording:
                recording = False
                _report("recording stop (success)", link.record("stop", success=True), out)
            elif a == "discard" and recording:
                recording = False
                _report("recording discarded",
                        link.record("stop", success=False, note="discarded"), out)
        tip = driver.ik.tip(st.q_des)
        controller.update(cmd, period, tip_xy=tip[:2])
        link.send(driver.trajectory(st.q_des, controller.tips(m, TICK_DT), st.seq, "teleop"))
        _account(stats, st)
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
        if next_t < time.monotonic() - 1.0:
            next_t = time.monotonic()  # far behind (a stalled machine): do not burst
    stats.last = link.latest()
    return stats


def _account(stats: LoopStats, st: State) -> None:
    stats.commands += 1
    stats.max_q_excess = max(stats.max_q_excess,
                             float(np.max(np.maximum(st.q - Q_MAX, Q_MIN - st.q))))
    stats.tip_z = (min(stats.tip_z[0], float(st.ee_pos[2])),
                   max(stats.tip_z[1], float(st.ee_pos[2])))
    stats.last = st


@dataclass
class ExpertRun:
    """How an expert run over Zenoh went."""

    success: bool
    seconds: float  # twin sim time the run took
    start_cost: float
    final_cost: float
    pos_err: float
    yaw_err_deg: float
    pushes: int
    stats: LoopStats


def run_expert(link: TwinLink, expert: PushTExpert, driver: TipDriver, rate: float = 30.0,
               m: int = 4, timeout: float = 60.0, after_seq: int = -1) -> ExpertRun:
    """Drive the twin with the scripted expert until success (held) or ``timeout`` sim s.

    ``after_seq``: ignore states up to this seq (e.g. those before a reset).
    """
    period = 1.0 / rate
    stats = LoopStats()
    st = link.wait_state(after_seq=after_seq)
    t0 = st.sim_time
    pose = body_pose(st, expert.body)
    j0 = float(pose_cost(pose, expert.goal, expert.cfg.rho))
    hold = expert.holding()
    success = False
    next_t = time.monotonic()
    while st.sim_time - t0 < timeout:
        st = link.latest()
        pose = body_pose(st, expert.body)
        if hold.update(st.sim_time, st.ee_pos[:2], pose):
            success = True
            break
        tips = expert.tips(st, m)
        link.send(driver.trajectory(st.q_des, tips, st.seq, "expert"))
        _account(stats, st)
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
        if next_t < time.monotonic() - 1.0:
            next_t = time.monotonic()
    dp, dy = expert.errors(pose)
    return ExpertRun(success, st.sim_time - t0, j0, float(pose_cost(pose, expert.goal,
                                                                      expert.cfg.rho)),
                     dp, math.degrees(dy), expert.pushes, stats)
