"""Synthetic but protocol-valid twin messages for the recording and dashboard tests."""

from __future__ import annotations

import math

import numpy as np

from realissim.protocol.limits import DOF, Q_MAX, Q_MIN
from realissim.protocol.messages import (
    BodyState,
    CameraFrame,
    Event,
    RobotMeasured,
    State,
    Sync,
    Trajectory,
)
from realissim.twind.scene import Scene, quat_from_yaw

RATE = 60.0


def synth_state(scene: Scene, i: int, t0: float = 0.0) -> State:
    """Tick ``i``: the arm sways about q_init, each body slides and turns."""
    t = t0 + i / RATE
    q = np.clip(scene.robot.q_init + 0.2 * np.sin(0.7 * t + np.arange(DOF)), Q_MIN, Q_MAX)
    q_des = np.clip(q + 0.01, Q_MIN, Q_MAX)
    qd = 0.14 * np.cos(0.7 * t + np.arange(DOF))
    n = len(scene.bodies)
    pos = np.array([b.init.pos + [0.05 * math.sin(t), 0.03 * t, 0.0] for b in scene.bodies])
    quat = np.array([quat_from_yaw(0.3 * t + k) for k in range(n)])
    linvel = np.tile([0.05 * math.cos(t), 0.03, 0.0], (n, 1))
    bodies = BodyState([b.name for b in scene.bodies], pos, quat, linvel,
                       np.tile([0, 0, 0.3], (n, 1)))
    ee = np.array([0.4, -0.1 + 0.001 * i, 0.05])
    s = State(seq=i, sim_time=t, wall_time=1.8e9 + t, mode="online" if i % 50 < 40 else "offline",
              q=q, qd=qd, q_des=q_des, bodies=bodies, ee_pos=ee,
              traj_id=f"traj-{i // 60}", traj_index=i % 32, traj_progress=(i % 60) / 59.0,
              traj_done=i % 60 == 59)
    return State.decode(s.encode())  # exactly what a subscriber would see: validated


def synth_sync(scene: Scene, i: int) -> Sync:
    """The tick's timing, photometric error per real camera and wrench per body."""
    cams = {c.name: {"loss": 0.1 + 0.001 * i, "pixels": 1000 + i} for c in scene.cameras if c.real}
    wr = {b.name: np.array([0.5, -0.2, 0.0, 0.0, 0.0, 0.01 * i]) for b in scene.bodies}
    return Sync(seq=i, stamp=1.8e9 + i / RATE, period_ms=1000 / RATE, tick_ms=2.0 + 0.01 * (i % 7),
                phases_ms={"physics": 0.4, "correct": 1.2}, overruns=i // 100, cameras=cams,
                wrenches=wr)


def synth_frame(cam: str, w: int, h: int, i: int, sim_time: float = -1.0) -> CameraFrame:
    """A deterministic gradient image that differs per frame and camera."""
    rng = np.random.default_rng(abs(hash((cam, i))) % (2**32))
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    return CameraFrame.from_image(img, seq=i, stamp=1.8e9 + i / RATE, sim_time=sim_time)


def synth_trajectory(scene: Scene, i: int, m: int = 32) -> Trajectory:
    """m waypoints from q_init toward a small offset, progress 0..1."""
    s = np.linspace(0.0, 1.0, m)
    q = np.clip(scene.robot.q_init + 0.1 * s[:, None] * np.sin(np.arange(DOF) + i), Q_MIN, Q_MAX)
    return Trajectory(np.column_stack([q, s]), 1.0, state_seq=i, id=f"traj-{i}")


def synth_measured(scene: Scene, i: int) -> RobotMeasured:
    """What a follower would report: q near the twin's, a small tracking error."""
    return RobotMeasured(seq=i, stamp=1.8e9 + i / RATE, q=scene.robot.q_init,
                         dq=np.zeros(DOF), status="following", tracking_error=0.001 * (i % 10),
                         twin_seq=i)


def synth_event(i: int) -> Event:
    """A warning as the daemon would publish it."""
    return Event("warning", f"synthetic warning {i}", source="test", level="warning",
                 stamp=1.8e9 + i / RATE)
