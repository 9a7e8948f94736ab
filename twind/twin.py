"""The twin core: one tick = commands in, correction, physics, trajectory, messages out.

It knows nothing of Zenoh: the server hands it validated commands and takes the
messages it produces, so the same core serves the online daemon and tests.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from realissim.protocol.messages import (
    BodyState,
    CameraFrame,
    ModeRequest,
    ResetRequest,
    RobotQ,
    State,
    Trajectory,
)

from .correction import Corrector, FrameStore, WorldView
from .physics import make_physics
from .physics.mujoco_backend import quat_rotate
from .scene import Scene
from .trajectory import TrajectoryFollower


class CommandError(ValueError):
    """A well-formed command that cannot be applied to this scene (unknown body...)."""


@dataclass
class TickOutput:
    """Messages one tick produced."""

    state: State
    robot_q: RobotQ
    cameras: dict[str, dict] = field(default_factory=dict)  # correction info per camera
    warning: str | None = None  # the correction failed this tick and recovered


class Twin:
    """The twin of one scene: physics world 0 is the online twin."""

    def __init__(self, scene: Scene, backend: str = "mujoco", device: str = "cpu",
                 mode: str = "online", corrector: Corrector | None = None,
                 clock: Callable[[], float] = time.time):
        self.scene = scene
        self.physics = make_physics(scene, backend, 1, device)
        self.mode = mode
        self.corrector = corrector
        self.clock = clock
        self.seq = 0
        self.traj = TrajectoryFollower(scene.robot.q_init)
        self.body_names = [b.name for b in scene.bodies]
        self.wrench = np.zeros((1, len(scene.bodies), 6))
        self.external = np.zeros((len(scene.bodies), 6))  # user wrench, e.g. tests, held
        self.frames = FrameStore.from_scene(scene)  # fed from the server's callbacks
        self._tip = np.array([0.0, 0.0, scene.robot.tool.tip_offset])
        self._sim_time = 0.0

    # ------------------------------------------------------------ commands
    def apply_trajectory(self, t: Trajectory) -> None:
        """Start following a validated trajectory from now."""
        self.traj.start(t.waypoints, t.horizon, self._sim_time, t.id)

    def apply_reset(self, r: ResetRequest) -> None:
        """Teleport bodies and/or the robot; the trajectory is cancelled."""
        unknown = [n for n in r.bodies if n not in self.body_names]
        if unknown:
            raise CommandError(f"ctl/reset: unknown body {unknown[0]!r} "
                               f"(scene bodies: {self.body_names})")
        st = self.physics.state()
        pos, quat = st.body_pos[0].copy(), st.body_quat[0].copy()
        q = st.q[0].copy()
        if r.to_initial:
            pos = np.array([b.init.pos for b in self.scene.bodies]).reshape(pos.shape)
            quat = np.array([b.init.quat for b in self.scene.bodies]).reshape(quat.shape)
            q = self.scene.robot.q_init.copy()
        for name, pose in r.bodies.items():
            k = self.body_names.index(name)
            pos[k], quat[k] = pose.pos, pose.quat
        if r.q is not None:
            q = r.q
        self.physics.set_state(0, q=q, body_pos=pos, body_quat=quat)
        self.traj.hold(q)
        self.external[:] = 0.0
        if self.corrector is not None:
            self.corrector.reset()

    def apply_mode(self, m: ModeRequest) -> bool:
        """Switch online/offline; returns True if the mode changed."""
        changed = m.mode != self.mode
        self.mode = m.mode
        if m.mode == "offline":
            self.frames.clear()
            self.wrench[:] = 0.0
        return changed

    def apply_frame(self, cam: str, frame: CameraFrame) -> None:
        """Validate and keep ``frame`` if it is its camera's newest (ProtocolError if bad)."""
        self.frames.accept(cam, frame, self.clock())

    def set_external_wrench(self, body: str, wrench: np.ndarray) -> None:
        """Hold an external wrench (world frame, at the COM) on ``body`` until reset."""
        self.external[self.body_names.index(body)] = wrench

    # ------------------------------------------------------------ the tick
    def tick(self, timing: dict[str, float]) -> TickOutput:
        """Advance the twin by one period and return the messages to publish."""
        t0 = time.perf_counter()
        cams: dict = {}
        warning = None
        if self.mode == "online" and self.corrector is not None:
            st = self.physics.state()
            lpos, lquat = self.physics.link_poses()
            c = self.corrector.correct(self.frames.latest(), WorldView(
                self._sim_time, st.q[0], st.body_pos[0], st.body_quat[0], st.body_linvel[0],
                st.body_angvel[0], lpos[0], lquat[0]), self.clock())
            self.wrench[0] = c.wrench
            cams, warning = c.cameras, c.warning
        else:
            self.wrench[0] = 0.0
        t1 = time.perf_counter()
        # q' for this tick is where the trajectory is at the tick's start. (Evaluating at
        # its end would let per-tick trajectories move the robot, but the scripted expert
        # is tuned to this schedule: send trajectories at most every second tick.)
        point = self.traj.at(self._sim_time)
        self.physics.step(point.q_des[None], self.wrench + self.external[None])
        t2 = time.perf_counter()
        st = self.physics.state()
        self._sim_time = float(st.time[0])
        lpos, lquat = self.physics.link_poses()
        b = self.physics.idx.tool_body
        ee = lpos[0, b] + quat_rotate(lquat[0, b], self._tip)
        now = self.clock()
        self.seq += 1
        state = State(self.seq, self._sim_time, now, self.mode, st.q[0], st.qd[0], point.q_des,
                      BodyState(self.body_names, st.body_pos[0], st.body_quat[0],
                                st.body_linvel[0], st.body_angvel[0]),
                      ee, self.traj.id, point.index, point.progress, point.done)
        rq = RobotQ(self.seq, now, self._sim_time, st.q[0], self.mode)
        t3 = time.perf_counter()
        timing.update(correct=(t1 - t0) * 1e3, physics=(t2 - t1) * 1e3, state=(t3 - t2) * 1e3)
        return TickOutput(state, rq, cams, warning)

    def sim_time(self) -> float:
        """Sim time of the last completed tick."""
        return self._sim_time
