"""The online twin: world 0 of the batched core, with commands, correction and renders.

One tick = commands applied, correction, ``core.step``, the messages to publish.
It knows nothing of Zenoh: the server hands it validated commands and publishes
the ``TickOutput`` it returns, so the same object serves the daemon and tests.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from realissim.protocol.limits import Q_MAX, Q_MIN
from realissim.protocol.messages import (
    Q_TOLERANCE,
    BodyState,
    CameraFrame,
    ModeRequest,
    ResetRequest,
    RobotMeasured,
    RobotQ,
    State,
    Trajectory,
)
from realissim.protocol.poses import quat_normalize

from .core import Control, TwinModel, TwinState, build, load_state, make_state, step
from .correction import Corrector, FrameStore, WorldView
from .physics.arm_pose import ArmPoser
from .scene import Scene
from .trajectory import TrajectoryPoint

log = logging.getLogger(__name__)


class CommandError(ValueError):
    """A well-formed command that cannot be applied to this scene (unknown body...)."""


# How far outside the ground plane (m), above it and below it a reset may put a body.
RESET_MARGIN_M = 0.5
RESET_MAX_HEIGHT_M = 2.0
RESET_MAX_DEPTH_M = 0.05


@dataclass
class TickOutput:
    """Everything one tick produced for the server to publish and record."""

    state: State
    robot_q: RobotQ
    cameras: dict[str, dict] = field(default_factory=dict)  # correction info per camera
    wrenches: dict[str, np.ndarray] = field(default_factory=dict)  # correction per body
    timing: dict[str, float] = field(default_factory=dict)  # ms per phase
    # link poses of world 0 after the tick: the render worker draws the twin from them
    link_pos: np.ndarray | None = None
    link_quat: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)  # to publish as events


class Twin:
    """The online twin: one world of the core, corrected from cameras in online mode."""

    def __init__(self, scene: Scene, backend: str = "mujoco", device: str = "cpu",
                 mode: str = "online", corrector: Corrector | None = None,
                 clock: Callable[[], float] = time.time, model: TwinModel | None = None):
        self.scene = scene
        self.model = model or build(scene, backend, device)
        self.state: TwinState = make_state(self.model, 1)
        self.mode = mode
        self.corrector = corrector
        self.clock = clock
        self.body_names = list(self.model.body_names)
        self.wrench = np.zeros((1, self.model.nbody, 6))  # last correction
        self.external = np.zeros((self.model.nbody, 6))  # user wrench, e.g. tests, held
        self.frames = FrameStore.from_scene(scene)  # fed from the server's callbacks
        self._last_good: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.starts: TwinState | None = None  # saved states ctl/reset can return to
        self._obs = None  # the observation after the last tick, while nothing moved the world
        self._obs_src = None
        self._measured: RobotMeasured | None = None  # the follower's newest, online
        self._arm_poser: ArmPoser | None = None  # made on first use (a host MjData)

    # ------------------------------------------------------------ read access
    @property
    def physics(self):
        """The physics backend of the online world (read it, do not step it)."""
        return self.state.physics

    @property
    def seq(self) -> int:
        """Number of the last completed tick."""
        return int(self.state.seq[0])

    def sim_time(self) -> float:
        """Sim time of the last completed tick."""
        return float(self.state.times()[0])

    def pose(self) -> dict:
        """Robot q and body origin poses now (the ``ctl/reset`` answer's fields)."""
        st = self.physics.state()
        return {"q": st.q[0].copy(), "body_pos": st.body_pos[0].copy(),
                "body_quat": st.body_quat[0].copy()}

    # ------------------------------------------------------------ commands
    def apply_trajectory(self, t: Trajectory) -> None:
        """Start following a validated trajectory from now."""
        self.state.start_trajectory(0, t.waypoints, t.horizon, t.id)

    def apply_reset(self, r: ResetRequest) -> None:
        """Teleport bodies and/or the robot; the trajectory is cancelled. Everything is
        checked before anything moves: a refused reset leaves the twin as it was."""
        unknown = [n for n in r.bodies if n not in self.body_names]
        if unknown:
            raise CommandError(f"ctl/reset: unknown body {unknown[0]!r} "
                               f"(scene bodies: {self.body_names})")
        if r.start is not None:
            self._check_start(r.start)
        poses = {}
        for name, pose in r.bodies.items():
            pos = self._check_position(name, pose.pos)  # its own CommandError, not a quat's
            try:
                poses[name] = (pos, quat_normalize(pose.quat))
            except ValueError as e:
                raise CommandError(f"ctl/reset: bodies.{name}.quat: {e}") from None
        q_new = None
        if r.q is not None:
            q_new = np.asarray(r.q, np.float64)
            if np.any(q_new < Q_MIN - Q_TOLERANCE) or np.any(q_new > Q_MAX + Q_TOLERANCE):
                raise CommandError("ctl/reset: q outside the Franka joint limits")
            # within the wire's tolerance of a limit: clamped onto it, as the twin holds it
            q_new = np.clip(q_new, Q_MIN, Q_MAX)
        if r.start is not None:
            self._reset_to_start(r.start)
            if not r.bodies and r.q is None:
                self._after_teleport()
                return  # exactly the saved state, bit for bit
        cur = self.pose()
        pos, quat, q = cur["body_pos"], cur["body_quat"], cur["q"]
        if r.to_initial:
            pos = np.array([b.init.pos for b in self.scene.bodies]).reshape(pos.shape)
            quat = np.array([b.init.quat for b in self.scene.bodies]).reshape(quat.shape)
            q = self.scene.robot.q_init.copy()
        for name, (p_k, q_k) in poses.items():
            k = self.body_names.index(name)
            pos[k], quat[k] = p_k, q_k
        if q_new is not None:
            q = q_new
        self.state.reset_world(0, q=q, body_pos=pos, body_quat=quat)
        self._after_teleport()

    def _after_teleport(self) -> None:
        self._obs = None
        self.external[:] = 0.0
        self._last_good = None
        if self.corrector is not None:
            self.corrector.reset()

    def _check_start(self, k: int) -> None:
        if self.starts is None:
            raise CommandError("ctl/reset: 'start' needs start states (twind serve --start-from)")
        if not 0 <= k < self.starts.nworld:
            raise CommandError(f"ctl/reset: start {k} out of range: {self.starts.nworld} "
                               "start states were loaded")

    def _reset_to_start(self, k: int) -> None:
        # the saved physics state exactly, except that sim time and seq go on (clients and
        # lockstep worlds rely on both increasing)
        seq, now = self.state.seq[0], self.sim_time()
        self.state.copy_world(self.starts, k, [0])
        row = self.physics.get_exact()[0]
        row[0] = now
        self.physics.set_exact([0], row[None])
        self.state.seq[0] = seq
        self.state.traj.hold(0, self.physics.state().q[0])

    def _check_position(self, name: str, p: np.ndarray) -> np.ndarray:
        g = self.scene.ground
        half = np.asarray(g.size, np.float64)  # the plane's half extents about its center
        c = np.asarray(g.center, np.float64)
        lo = np.array([*(c - half - RESET_MARGIN_M), g.z - RESET_MAX_DEPTH_M])
        hi = np.array([*(c + half + RESET_MARGIN_M), g.z + RESET_MAX_HEIGHT_M])
        p = np.asarray(p, np.float64)
        if not np.all(np.isfinite(p)) or np.any(p < lo) or np.any(p > hi):
            raise CommandError(f"ctl/reset: bodies.{name}.pos {p.tolist()} is outside the "
                               f"scene (x, y, z within {lo.round(3).tolist()} .. "
                               f"{hi.round(3).tolist()})")
        return p

    def apply_mode(self, m: ModeRequest) -> bool:
        """Switch online/offline; returns True if the mode changed."""
        changed = m.mode != self.mode
        self.mode = m.mode
        if m.mode == "offline":
            # the correction stops, but the frames stay: they pace a lockstep twin in either
            # mode (a world that sent this state's frame set before the switch would otherwise
            # stall the twin), and online again a frame acts only while it is fresh
            self.wrench[:] = 0.0
            if self.corrector is not None:
                self.corrector.reset()
        return changed

    def apply_frame(self, cam: str, frame: CameraFrame) -> None:
        """Validate and keep ``frame`` if it is its camera's newest (ProtocolError if bad)."""
        self.frames.accept(cam, frame, self.clock())

    def apply_measured(self, m: RobotMeasured) -> None:
        """Keep the follower's newest measurement of the real arm (``robot/measured``)."""
        self._measured = m

    def _arm_seen(self, obs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, link_pos, link_quat) of the arm the cameras see: the follower's measured
        joints while they follow a recent twin tick, else the twin's own."""
        m, within = self._measured, self.scene.correction.measured_arm_s
        own = obs.q[0], obs.link_pos[0], obs.link_quat[0]
        if m is None or within <= 0 or m.twin_seq < 0:
            return own
        if not 0 <= (self.seq - m.twin_seq) / self.scene.physics.rate <= within:
            # the follower stopped or went away (its last q may be anywhere), or it
            # follows ticks of before a restart of the count
            return own
        if self._arm_poser is None:
            self._arm_poser = ArmPoser(self.model.mjm, self.model.idx)
        q = np.clip(m.q, Q_MIN, Q_MAX)
        return (q, *self._arm_poser.poses(q, obs.link_pos[0], obs.link_quat[0]))

    def frames_ready(self, lag: float) -> bool:
        """Lockstep: every real camera has a frame at most ``lag`` s of sim time behind."""
        need = self.sim_time() - lag - 1e-9
        frames = self.frames.latest()
        return all(c.name in frames and frames[c.name].sim_time >= need
                   for c in self.scene.cameras if c.real)

    def set_external_wrench(self, body: str, wrench: np.ndarray) -> None:
        """Hold an external wrench (world frame, at the COM) on ``body`` until reset."""
        self.external[self.model.body_index(body)] = wrench

    def save(self, path: str | Path) -> Path:
        """Write the online world's state to a file (``core.load_state`` reads it)."""
        return self.state.save(path)

    def load(self, path: str | Path, index: int = 0) -> None:
        """Continue from world ``index`` of a saved state file, which stays loaded as the start
        states ``ctl/reset {start: k}`` returns to; the correction starts afresh."""
        src = load_state(self.model, path)
        if not 0 <= index < src.nworld:
            raise IndexError(f"{path} holds {src.nworld} states; index {index} is out of range")
        self.starts = src
        self.state.copy_world(src, index, [0])
        self.state.seq[0] = 0  # a new run: the first state published is seq 0
        self._after_teleport()

    # ------------------------------------------------------------ the tick
    def tick(self, timing: dict[str, float] | None = None) -> TickOutput:
        """Advance the twin by one period and return the messages to publish."""
        timing = {} if timing is None else timing
        warnings: list[str] = []
        t0 = time.perf_counter()
        cams: dict = {}
        if self.mode == "online" and self.corrector is not None:
            # the last tick's observation, unless something moved the world since (the
            # backend hands out the same state object until it changes)
            obs = self._obs
            if obs is None or self._obs_src is not self.physics.state():
                obs = self.state.observe()
            q, link_pos, link_quat = self._arm_seen(obs)
            c = self.corrector.correct(self.frames.latest(), WorldView(
                self.sim_time(), q, obs.body_pos[0], obs.body_quat[0], obs.body_linvel[0],
                obs.body_angvel[0], link_pos, link_quat), self.clock())
            self.wrench[0] = c.wrench
            cams = c.cameras
            if c.warning:
                warnings.append(f"correction: {c.warning}")
        else:
            self.wrench[0] = 0.0
        t1 = time.perf_counter()
        # q' for this tick is where the trajectory is at the tick's start. (Evaluating at
        # its end would let per-tick trajectories move the robot, but the scripted expert
        # is tuned to this schedule: send trajectories at most every second tick.)
        pts = step(self.model, self.state, Control(wrench=self.wrench + self.external[None]))
        t2 = time.perf_counter()
        obs = self.state.observe()
        if self._unstable(obs):
            warnings.append(self._recover())
            obs = self.state.observe()
        self._obs, self._obs_src = obs, self.physics.state()  # for the next correction
        state, rq = self._messages(obs, pts.world(0))
        t3 = time.perf_counter()
        timing.update(correct=(t1 - t0) * 1e3, physics=(t2 - t1) * 1e3, state=(t3 - t2) * 1e3)
        wrenches = {n: self.wrench[0, i].copy() for i, n in enumerate(self.body_names)}
        # renders happen on the server's render worker, never in the tick
        return TickOutput(state, rq, cams, wrenches, timing, warnings=warnings,
                          link_pos=obs.link_pos[0], link_quat=obs.link_quat[0])

    def tick_preview(self) -> TickOutput:
        """The messages of the current state without advancing it (the state before tick 1)."""
        obs = self.state.observe()
        tr = self.state.traj
        point = TrajectoryPoint(tr.last_q[0].copy(), int(tr.last_index[0]),
                                float(tr.last_progress[0]), bool(tr.last_done[0]))
        state, rq = self._messages(obs, point)
        return TickOutput(state, rq, wrenches={n: self.wrench[0, i].copy()
                                               for i, n in enumerate(self.body_names)})

    def _messages(self, obs, point: TrajectoryPoint) -> tuple[State, RobotQ]:
        now = self.clock()
        seq, sim_time = self.seq, float(obs.time[0])
        state = State(seq, sim_time, now, self.mode, obs.q[0], obs.qd[0], point.q_des,
                      BodyState(self.body_names, obs.body_pos[0], obs.body_quat[0],
                                obs.body_linvel[0], obs.body_angvel[0]),
                      obs.ee_pos[0], self.state.traj.ids[0], point.index, point.progress,
                      point.done)
        # contacts can press a joint a little past its limit; the follower must never be
        # told to go there
        q = np.clip(obs.q[0], Q_MIN, Q_MAX)
        return state, RobotQ(seq, now, sim_time, q, self.mode)

    def _unstable(self, obs) -> bool:
        bad = bool(self.physics.unstable()[0])
        finite = bool(np.isfinite(obs.q[0].sum() + obs.body_pos[0].sum() + obs.body_quat[0].sum()))
        if finite and not bad:
            # the observation's arrays are new after every change: keeping them is enough
            self._last_good = (obs.q[0], obs.body_pos[0], obs.body_quat[0])
        return bad or not finite

    def _recover(self) -> str:
        """Put the world back at its last good pose, at rest (the physics diverged)."""
        if self._last_good is None:
            q = self.scene.robot.q_init.copy()
            pos = np.array([b.init.pos for b in self.scene.bodies])
            quat = np.array([b.init.quat for b in self.scene.bodies])
            where = "the scene's initial state"
        else:
            q, pos, quat = self._last_good
            where = "its last good pose, at rest"
        self.state.reset_world(0, q=q, body_pos=pos, body_quat=quat)
        self.physics.unstable()  # the recovery itself is not a new instability
        if self.corrector is not None:
            self.corrector.reset()
        return f"physics diverged at tick {self.seq}; the world was restored to {where}"
