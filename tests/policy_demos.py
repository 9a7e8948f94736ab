"""Expert demonstrations for the policy tests: the scripted expert drives an offline Twin
in-process (no Zenoh) and a real ``Recorder`` writes each episode to an MCAP file."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from realissim.policy.driver import TipDriver
from realissim.policy.expert import TICK_DT, PushTExpert, body_pose
from realissim.protocol.messages import BodyPose, ResetRequest
from realissim.protocol.poses import quat_from_yaw
from realissim.twind.describe import describe_scene
from realissim.twind.recording import Recorder
from realissim.twind.scene import Scene
from realissim.twind.twin import Twin


def record_expert_demo(scene: Scene, start: Sequence[float], path: Path, seed: int = 0,
                       max_sim_s: float = 8.0, period: int = 2, m: int = 2,
                       body: str = "tblock",
                       on_state: Callable[[Recorder, object], None] | None = None) -> bool:
    """One expert episode from block pose (x, y, yaw) recorded to ``path``; True on success.

    The same loop as ``run_expert_offline``: a command of ``m`` waypoints every
    ``period`` ticks, success once the block has been within tolerance for settle_s.
    ``on_state(recorder, state)`` runs after each state is written (e.g. to add frames).
    """
    twin = Twin(scene, mode="offline")
    z0 = float(scene.body(body).init.pos[2])
    twin.apply_reset(ResetRequest(bodies={body: BodyPose(np.array([start[0], start[1], z0]),
                                                         quat_from_yaw(start[2]))},
                                  q=scene.robot.q_init.copy()))
    expert = PushTExpert(describe_scene(scene), body, seed=seed)
    driver = TipDriver(expert.ik, TICK_DT)
    rec = Recorder(path, scene, {"source": "test-expert", "seed": seed})
    out = twin.tick({})
    hold, success, ticks = expert.holding(), False, 0
    while True:
        st = out.state
        rec.write_state(st)
        if on_state is not None:
            on_state(rec, st)
        pose = body_pose(st, body)
        if hold.update(st.sim_time, st.ee_pos[:2], pose):
            success = True
            break
        if st.sim_time >= max_sim_s:
            break
        if ticks % period == 0:
            traj = driver.trajectory(st.q_des, expert.tips(st, m), st.seq, "expert")
            twin.apply_trajectory(traj)
            rec.write_command(traj)
        out = twin.tick({})
        ticks += 1
    rec.close(success=success)
    return success


def record_expert_demos(scene: Scene, starts: Sequence[Sequence[float]], folder: Path,
                        max_sim_s: float = 8.0,
                        on_state: Callable[[Recorder, object], None] | None = None
                        ) -> list[Path]:
    """One recording per start pose, ``demo-NNN.mcap`` in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, s in enumerate(starts):
        p = folder / f"demo-{k:03d}.mcap"
        record_expert_demo(scene, s, p, seed=k, max_sim_s=max_sim_s, on_state=on_state)
        paths.append(p)
    return paths
