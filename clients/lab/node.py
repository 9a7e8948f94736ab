"""The lab on the wire: camera frames, ground truth and the robot interface over Zenoh.

Two clocks. Real time (default): physics paced by the wall clock at 1 kHz in the
calling thread, cameras rendered in their own thread from snapshots (a slow
renderer drops frames, never slows the robot). Lockstep: the lab follows the
twin's ``state.sim_time``, stepping physics up to it and rendering every 1/fps of
sim time in the calling thread, so slow machines give the same frames.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import mujoco
import numpy as np
import zenoh

from realissim.protocol.events import EventPublisher
from realissim.protocol.keys import Keys
from realissim.protocol.messages import (
    JointState,
    LabTruth,
    ProtocolError,
    ResetRequest,
    State,
    reply,
)
from realissim.protocol.poses import yaw_from_quat

from ..camera.publisher import CameraWire, encode_frame
from .config import LabConfig
from .lab import CameraSensor, camera_info
from .world import CommandError, LabWorld

log = logging.getLogger("realissim.lab")

MAX_LAG_S = 0.05  # real time: further behind than this, the lab slips its clock instead
IDLE_STATE_PERIOD_S = 0.02  # lockstep: keep the robot state fresh while the twin is quiet


@dataclass
class _Snapshot:
    """One capture instant: what every camera renders."""

    sim_time: float
    stamp: float
    qpos: np.ndarray


@dataclass
class LabStats:
    """Counters the node logs and tests read."""

    steps: int = 0
    frames: int = 0
    frames_dropped: int = 0
    render_s: float = 0.0
    renders: int = 0
    cmds: int = 0
    cmds_rejected: int = 0
    slips: int = 0
    states: int = 0

    @property
    def render_ms(self) -> float:
        """Mean time to render one camera image, ms."""
        return 1e3 * self.render_s / max(1, self.renders)


class _Cameras:
    """Renders snapshots and publishes frames (after the configured latency) and infos.

    Frames and infos go out through the real cameras' wire (``camera.publisher``): the
    same publishers, encoding and liveliness tokens as ``realissim-camera``. Only the
    clock differs: the lab captures on sim time, so it keeps its own schedule.
    """

    def __init__(self, node: LabNode):
        self.node = node
        self.cfg = node.cfg
        self.sensor = CameraSensor(self.cfg.gap.pixel_noise, self.cfg.gap.seed)
        self.renderer = None
        self.view = mujoco.MjData(node.world.model)
        self.queue: deque[tuple[float, str, bytes]] = deque()  # (due clock, camera, payload)
        self.frame_seq = 0

    def open(self) -> None:
        from .render import make_renderer  # an OpenGL context belongs to the calling thread

        self.renderer = make_renderer(self.node.world.model, self.cfg.cameras, self.cfg.render)
        log.info("cameras render with %s", type(self.renderer).__name__)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def capture(self, snap: _Snapshot, due: float) -> None:
        """Render every camera at ``snap`` and queue the frames for publication at ``due``."""
        m = self.node.world.model
        self.view.qpos[:] = snap.qpos
        mujoco.mj_kinematics(m, self.view)
        mujoco.mj_camlight(m, self.view)
        st = self.node.stats
        t0 = time.perf_counter()
        imgs = self.renderer.render_all(self.view)  # warp traces every camera in one launch
        st.render_s += time.perf_counter() - t0
        st.renders += len(imgs)
        for cal in self.cfg.cameras:
            img = self.sensor.expose(imgs[cal.name])
            payload = encode_frame(img, self.frame_seq, snap.stamp, "rgb8",
                                   sim_time=snap.sim_time)
            self.queue.append((due, cal.name, payload))
        self.frame_seq += 1

    def flush(self, clock: float) -> None:
        """Publish every queued frame whose due time has come on ``clock``."""
        while self.queue and self.queue[0][0] <= clock:
            _, name, payload = self.queue.popleft()
            self.node.wire.frame(name, payload)
            self.node.stats.frames += 1

    def publish_info(self) -> None:
        """``camera/<name>/info`` for every camera (true calibration)."""
        for cal in self.cfg.cameras:
            self.node.wire.info(cal.name, camera_info(cal))


class LabNode:
    """The lab process's wiring: one world, its cameras and robot, one Zenoh session."""

    def __init__(self, session: zenoh.Session, cfg: LabConfig, twin: str = "twin",
                 ident: str = "0", lockstep: bool = False):
        self.session, self.cfg, self.lockstep = session, cfg, lockstep
        self.keys = Keys(twin)
        self.world = LabWorld(cfg)
        self.stats = LabStats()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._twin_time: float | None = None  # newest twin sim_time (lockstep)
        self._offset: float | None = None  # twin time - lab time
        self._state_seq = 0
        self._truth_seq = 0
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.failure: BaseException | None = None  # what stopped the camera thread, if anything
        k = self.keys
        self._handles = [session.declare_subscriber(k.lab_robot_cmd, self._on_cmd),
                         session.declare_queryable(k.lab_reset, self._on_reset)]
        if lockstep:
            self._handles.append(session.declare_subscriber(k.state, self._on_state))
        self._token = session.liveliness().declare_token(k.alive("lab", ident))
        # small, frequent messages go out express
        for key in (k.lab_robot_state, k.lab_truth):
            self._pubs[key] = session.declare_publisher(key, express=True)
        self.events = EventPublisher(session, k, "lab", log)
        # lockstep frames are part of the simulation (the twin waits for them): never dropped;
        # in real time a congested link drops frames, as a real camera's grabber does
        self.wire = CameraWire(session, k, [cal.name for cal in cfg.cameras],
                               "block" if lockstep else "drop", "lab", events=self.events)
        self.cameras = _Cameras(self)

    # ------------------------------------------------------------ wire helpers
    def put(self, key: str, payload: bytes) -> None:
        """Publish on a declared key."""
        self._pubs[key].put(payload)

    def event(self, kind: str, reason: str, level: str = "info", **detail) -> None:
        """Publish an ``events`` message (rate-limited with its log line: protocol.events)."""
        self.events.event(kind, reason, level, **detail)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        try:
            msg = JointState.decode(sample.payload.to_bytes())
            self.world.set_target(msg.q, msg.dq)
        except (ProtocolError, CommandError) as e:
            self.stats.cmds_rejected += 1
            self.event("rejected", f"lab/robot/cmd: {e}", "warning", key=self.keys.lab_robot_cmd)
            return
        self.stats.cmds += 1

    def _on_reset(self, query: zenoh.Query) -> None:
        """``lab/ctl/reset``: teleport the block to rest at a pose (episode resets).

        Only the block: the robot is the follower's, and moves only by its commands.
        """
        try:
            body = query.payload.to_bytes() if query.payload is not None else None
            if body is None:
                raise ProtocolError("lab/ctl/reset: query needs a msgpack payload")
            req = ResetRequest.decode(body)
            name = self.cfg.block.name
            if req.q is not None or req.to_initial or req.start is not None:
                raise ProtocolError("lab/ctl/reset: only body poses (the lab's robot moves by "
                                    "lab/robot/cmd alone)")
            if set(req.bodies) - {name}:
                raise ProtocolError(f"lab/ctl/reset: unknown body {sorted(set(req.bodies))} "
                                    f"(the lab has {name!r})")
            t = self.cfg.table
            for pose in req.bodies.values():
                lo = np.asarray(t.center) - np.asarray(t.size) / 2
                hi = np.asarray(t.center) + np.asarray(t.size) / 2
                if not (np.all(pose.pos[:2] >= lo) and np.all(pose.pos[:2] <= hi)):
                    raise ProtocolError(f"lab/ctl/reset: {name} at {pose.pos[:2].tolist()} is "
                                        f"off the table ({lo.tolist()} .. {hi.tolist()})")
                self.world.set_block_pose(pose.pos[:2], yaw_from_quat(pose.quat))
            pos, quat = self.world.block_pose()
            ans = reply(True, sim_time=self.world.time, body_pos=pos, body_quat=quat)
            self.event("reset", f"{name} teleported to {np.round(pos[:2], 4).tolist()}")
        except ProtocolError as e:
            self.event("rejected", str(e), "warning", key=self.keys.lab_reset)
            ans = reply(False, reason=str(e))
        try:
            query.reply(query.key_expr, ans)
        except Exception as e:  # the asker went away
            log.debug("lab/ctl/reset reply failed: %s", e)

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            st = State.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self.event("rejected", f"state (lockstep clock): {e}", "warning", key=self.keys.state)
            return
        with self._wake:
            self._twin_time = st.sim_time
            self._wake.notify()

    def publish_state(self) -> None:
        """Measured joints on ``lab/robot/state`` (and what a flood of bad commands cost)."""
        q, dq = self.world.joint_state()
        msg = JointState(self._state_seq, time.time(), q, dq)
        self.put(self.keys.lab_robot_state, msg.encode())
        self._state_seq += 1
        self.stats.states += 1
        if self._state_seq % 100 == 0:
            self.events.flush()

    def publish_truth(self, sim_time: float) -> None:
        """Ground truth on ``lab/truth``."""
        q, _ = self.world.joint_state()
        msg = LabTruth(self._truth_seq, time.time(), sim_time, q, self.world.bodies())
        self.put(self.keys.lab_truth, msg.encode())
        self._truth_seq += 1

    # ------------------------------------------------------------ running
    def run(self, stop: threading.Event, duration: float = 0.0) -> None:
        """Run until ``stop`` is set (or ``duration`` wall seconds pass, if > 0)."""
        mode = "lockstep" if self.lockstep else "real time"
        c0 = self.cfg.cameras[0]
        self.event("info", f"lab started ({mode}, {len(self.cfg.cameras)} cameras "
                   f"{c0.width}x{c0.height} at {self.cfg.render.fps:g} fps)")
        deadline = time.monotonic() + duration if duration > 0 else math.inf
        if self.lockstep:
            self._run_lockstep(stop, deadline)
        else:
            self._run_realtime(stop, deadline)
        log.info("lab stopped: %d steps, %d frames (%d dropped), render %.1f ms/image, "
                 "%d commands (%d refused), %d clock slips", self.stats.steps, self.stats.frames,
                 self.stats.frames_dropped, self.stats.render_ms, self.stats.cmds,
                 self.stats.cmds_rejected, self.stats.slips)

    def _periods(self) -> tuple[int, int, float]:
        dt = self.world.dt
        pb = self.cfg.publish
        return (max(1, round(pb.truth_period / dt)), max(1, round(pb.state_period / dt)),
                1.0 / self.cfg.render.fps)

    def _run_realtime(self, stop: threading.Event, deadline: float) -> None:
        w, dt = self.world, self.world.dt
        truth_every, state_every, frame_period = self._periods()
        mailbox: list[_Snapshot | None] = [None]
        cond = threading.Condition()
        done = threading.Event()  # either thread ending ends both
        ready = threading.Event()
        render_thread = threading.Thread(target=self._render_loop,
                                         args=(done, mailbox, cond, ready),
                                         name="lab-render", daemon=True)
        render_thread.start()
        # The world's clock starts once the cameras can render: building a renderer (warp's
        # module load, the scene's BVH) holds the GIL for seconds, and a clock running meanwhile
        # would stall the robot's state stream (the follower stops on a stale lab) and then slip.
        while not (ready.wait(0.1) or stop.is_set() or done.is_set()):
            pass
        t0, n0 = time.perf_counter(), w.nstep
        next_frame = 0.0  # sim time of the next capture
        next_truth = next_state = w.nstep
        max_lag = max(1, round(MAX_LAG_S / dt))
        try:
            while not (stop.is_set() or done.is_set()) and time.monotonic() < deadline:
                due = n0 + int((time.perf_counter() - t0) / dt)
                behind = due - w.nstep
                if behind <= 0:
                    wait = t0 + (w.nstep - n0 + 1) * dt - time.perf_counter()
                    if wait > 0:
                        time.sleep(wait)
                    continue
                if behind > max_lag:  # the machine stalled: resume from now, do not fast-forward
                    self.stats.slips += 1
                    n0 -= behind - 1
                    behind = 1
                w.step(behind)
                self.stats.steps += behind
                if w.nstep >= next_state:
                    self.publish_state()
                    next_state = w.nstep + state_every
                if w.nstep >= next_truth:
                    self.publish_truth(w.time)
                    next_truth = w.nstep + truth_every
                if w.time >= next_frame - 1e-9:
                    sim_t, qpos = w.snapshot()
                    snap = _Snapshot(sim_t, time.time(), qpos)
                    with cond:
                        if mailbox[0] is not None:
                            self.stats.frames_dropped += 1  # the renderer is still busy
                        mailbox[0] = snap
                        cond.notify()
                    next_frame += frame_period * max(1, math.floor((sim_t - next_frame)
                                                                    / frame_period) + 1)
        finally:
            done.set()
            with cond:
                cond.notify()
            render_thread.join(timeout=10)
        if self.failure is not None:
            raise RuntimeError("lab camera thread failed") from self.failure

    def _render_loop(self, stop: threading.Event, mailbox: list, cond: threading.Condition,
                     ready: threading.Event) -> None:
        cams = self.cameras
        lat = self.cfg.gap.frame_latency
        try:
            cams.open()
            ready.set()
            cams.publish_info()
            next_info = time.monotonic() + self.cfg.publish.info_period
            while not stop.is_set():
                with cond:
                    timeout = 0.1
                    if cams.queue:
                        timeout = min(timeout, max(0.0, cams.queue[0][0] - time.time()))
                    if mailbox[0] is None:
                        cond.wait(timeout)
                    snap, mailbox[0] = mailbox[0], None
                if snap is not None:
                    cams.capture(snap, snap.stamp + lat)
                cams.flush(time.time())
                if time.monotonic() >= next_info:
                    cams.publish_info()
                    next_info += self.cfg.publish.info_period
        except Exception as e:  # reported by the physics thread, which then stops
            log.exception("lab camera thread failed")
            self.failure = e
            stop.set()
        finally:
            cams.close()

    def _run_lockstep(self, stop: threading.Event, deadline: float) -> None:
        w, dt = self.world, self.world.dt
        truth_every, _, frame_period = self._periods()
        cams = self.cameras
        lat = self.cfg.gap.frame_latency
        cams.open()
        try:
            cams.publish_info()
            self.publish_truth(w.time)
            self.publish_state()
            next_info = time.monotonic() + self.cfg.publish.info_period
            next_idle_state = time.monotonic() + IDLE_STATE_PERIOD_S
            last_target: float | None = None
            next_frame = 0.0  # twin time of the next capture
            grid_resume: float | None = None  # after the frame at an anchor: back on the grid
            next_truth = w.nstep + truth_every
            while not stop.is_set() and time.monotonic() < deadline:
                with self._wake:
                    if self._twin_time is None or self._twin_time == last_target:
                        self._wake.wait(IDLE_STATE_PERIOD_S)
                    target = self._twin_time
                now = time.monotonic()
                if now >= next_info:
                    cams.publish_info()
                    next_info = now + self.cfg.publish.info_period
                if target is None or target == last_target:
                    if now >= next_idle_state:  # time is frozen: the robot is where it was
                        self.publish_state()
                        next_idle_state = now + IDLE_STATE_PERIOD_S
                    continue
                if self._offset is None or (last_target is not None and target < last_target):
                    if self._offset is not None:
                        self.event("warning", f"twin time went back to {target:.3f} s: "
                                   "lockstep clock re-anchored", "warning")
                    self._offset = target - w.time
                    # capture at the anchor itself, then go on on the grid fixed at 0: the
                    # twin waits for a frame no older than its lag, and the next grid point
                    # can lie a whole frame period ahead of the time it is holding at (it
                    # cost a 5 s lockstep timeout each time the lab joined off the grid)
                    next_frame = target
                    grid_resume = math.ceil((target - 1e-9) / frame_period) * frame_period
                    if grid_resume <= target + 1e-9:
                        grid_resume += frame_period  # on the grid: the anchor frame is on it
                last_target = target
                goal = math.floor((target - self._offset) / dt + 1e-6)
                while True:
                    frame_step = math.ceil((next_frame - self._offset) / dt - 1e-6)
                    if w.nstep >= frame_step:
                        if goal - w.nstep >= frame_period / dt:
                            self.stats.frames_dropped += 1  # far behind the twin: skip ahead
                        else:
                            sim_t, qpos = w.snapshot()
                            cams.capture(_Snapshot(sim_t + self._offset, time.time(), qpos),
                                         sim_t + self._offset + lat)
                        if grid_resume is not None:
                            next_frame, grid_resume = grid_resume, None
                        else:
                            next_frame += frame_period
                        continue
                    if w.nstep >= goal:
                        break
                    n = min(goal, frame_step, next_truth) - w.nstep
                    w.step(n)
                    self.stats.steps += n
                    if w.nstep >= next_truth:
                        self.publish_truth(w.time + self._offset)
                        next_truth = w.nstep + truth_every
                self.publish_state()
                next_idle_state = time.monotonic() + IDLE_STATE_PERIOD_S
                cams.flush(w.time + self._offset)
        finally:
            cams.close()

    def close(self) -> None:
        """Undeclare everything this node declared (the session stays open)."""
        self.wire.close()  # frames, infos and the cameras' liveliness
        self.events.close()
        for h in [*self._handles, self._token, *self._pubs.values()]:
            try:
                h.undeclare()
            except Exception as e:  # a closed session has undeclared already
                log.debug("undeclare failed: %s", e)
        self._handles, self._pubs = [], {}
