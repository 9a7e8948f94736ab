"""The twin core in-process: external wrenches, the trajectory schedule, reset."""

from __future__ import annotations

import numpy as np
import pytest

from realissim.protocol.messages import ResetRequest, Trajectory
from realissim.twind.scene import load_scene
from realissim.twind.trajectory import TrajectoryFollower
from realissim.twind.twin import CommandError, Twin


@pytest.fixture()
def twin() -> Twin:
    return Twin(load_scene("pusht"))


@pytest.mark.parametrize("direction", [(1, 0), (0, -1), (-0.6, 0.8)])
def test_external_force_moves_block_along_it(twin, direction):
    d = np.array([*direction, 0.0])
    p0 = twin.physics.state().body_pos[0, 0].copy()
    twin.set_external_wrench("tblock", np.concatenate([2.0 * d, np.zeros(3)]))  # > friction 1.2 N
    timing: dict = {}
    for _ in range(30):
        out = twin.tick(timing)
    dp = out.state.bodies.pos[0] - p0
    assert np.linalg.norm(dp[:2]) > 0.01
    cos = dp[:2] @ d[:2] / np.linalg.norm(dp[:2])
    assert cos > 0.98, f"moved {dp.round(4)} for force along {d}"
    assert abs(dp[2]) < 2e-3


def test_torque_turns_block(twin):
    twin.set_external_wrench("tblock", np.array([0, 0, 0, 0, 0, 0.5]))
    timing: dict = {}
    for _ in range(30):
        out = twin.tick(timing)
    assert out.state.bodies.angvel[0, 2] > 0.1  # counter-clockwise about +z


def test_trajectory_schedule_interpolates_and_holds():
    q0 = np.zeros(7)
    f = TrajectoryFollower(q0)
    w = np.zeros((4, 8))
    w[:, 0] = [0.1, 0.2, 0.3, 0.4]
    w[:, 7] = [0.25, 0.5, 0.75, 1.0]
    f.start(w, 1.0, now=10.0)
    assert f.at(10.0).q_des[0] == pytest.approx(0.0)
    assert f.at(10.125).q_des[0] == pytest.approx(0.05)  # halfway to waypoint 0
    p = f.at(10.5)
    assert p.q_des[0] == pytest.approx(0.2) and p.index == 2 and not p.done
    p = f.at(11.2)
    assert p.done and p.q_des[0] == pytest.approx(0.4) and p.progress == 1.0
    # a new trajectory starts from the held q'
    w2 = np.zeros((2, 8))
    f.start(w2, 0.5, now=12.0)
    assert f.at(12.0).q_des[0] == pytest.approx(0.4)


def test_new_trajectory_starts_from_current_q_des(twin):
    q0 = twin.scene.robot.q_init
    w = np.column_stack([np.tile(q0 + 0.1, (8, 1)), np.linspace(0, 1, 8)])
    twin.apply_trajectory(Trajectory(w, 1.0))
    timing: dict = {}
    out = twin.tick(timing)
    # the first tick of a trajectory holds the q' in force: no step at the start
    assert np.abs(out.state.q_des - q0).max() < 1e-12
    out = twin.tick(timing)
    assert np.abs(out.state.q_des - q0).max() == pytest.approx(0.1 * 8 / 60)


def test_reset_unknown_body_raises(twin):
    from realissim.protocol.messages import BodyPose

    with pytest.raises(CommandError, match="unknown body"):
        twin.apply_reset(ResetRequest({"x": BodyPose(np.zeros(3), np.array([1.0, 0, 0, 0]))}))
