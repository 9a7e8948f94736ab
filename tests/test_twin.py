"""The twin core in-process: external wrenches, the trajectory schedule, reset."""

from __future__ import annotations

import numpy as np
import pytest

from realissim.protocol.messages import ResetRequest, Trajectory
from realissim.twind.physics.arm_pose import ArmPoser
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


class _Seen:
    """A corrector that keeps the world the twin hands it (the wrench it returns is zero)."""

    def __init__(self):
        self.worlds = []

    def correct(self, frames, world, wall_now):
        from realissim.twind.correction import Correction

        self.worlds.append(world)
        return Correction(np.zeros((len(world.body_pos), 6)))

    def reset(self):
        pass

    def set_calibration(self, camera, info):
        return None


def test_the_correction_sees_the_arm_where_the_follower_measured_it():
    """Online, the arm the correction draws is the real one (robot/measured) while it follows
    a recent tick; a stale, pre-restart or switched-off measurement gives the twin's arm."""
    import dataclasses

    from realissim.protocol.messages import RobotMeasured

    scene = load_scene("pusht")
    seen = _Seen()
    twin = Twin(scene, mode="online", corrector=seen)
    q_twin = twin.pose()["q"]
    q_real = q_twin + np.array([0.2, -0.15, 0.1, 0.2, 0.0, -0.1, 0.3])
    # the link poses of an arm at q_real, from the physics itself
    ref = Twin(scene, mode="offline")
    ref.apply_reset(ResetRequest(q=q_real))
    for _ in range(3):
        twin.tick()
    twin.apply_measured(RobotMeasured(0, 0.0, q_real, np.zeros(7), "following", 0.0,
                                      twin_seq=twin.seq))
    twin.tick()
    w = seen.worlds[-1]
    assert np.allclose(w.q, q_real)
    obs = ref.state.observe()
    arm = ArmPoser(twin.model.mjm, twin.model.idx).links
    assert len(arm) >= 8 and twin.model.idx.tool_body in arm
    assert np.allclose(w.link_pos[arm], obs.link_pos[0, arm], atol=1e-9)
    assert np.allclose(w.link_quat[arm], obs.link_quat[0, arm], atol=1e-9)
    # the block is where the twin has it, not moved with the arm
    assert np.allclose(w.body_pos, twin.physics.state().body_pos[0], atol=1e-3)
    # the twin's own arm did not move: only the correction's picture of it
    assert np.allclose(twin.pose()["q"], q_twin, atol=1e-3)
    # stale: the follower's last message follows a tick more than measured_arm_s back
    for _ in range(int(scene.correction.measured_arm_s * scene.physics.rate) + 2):
        twin.tick()
    assert np.allclose(seen.worlds[-1].q, twin.state.observe().q[0], atol=1e-9)
    # a measurement of a tick the twin has not reached (from before a restart of the count)
    twin.apply_measured(RobotMeasured(1, 0.0, q_real, np.zeros(7), "following", 0.0,
                                      twin_seq=twin.seq + 100))
    twin.tick()
    assert not np.allclose(seen.worlds[-1].q, q_real, atol=1e-3)
    # switched off in the scene
    off = dataclasses.replace(scene, correction=dataclasses.replace(scene.correction,
                                                                    measured_arm_s=0.0))
    seen_off = _Seen()
    twin_off = Twin(off, mode="online", corrector=seen_off)
    twin_off.apply_measured(RobotMeasured(0, 0.0, q_real, np.zeros(7), "following", 0.0,
                                          twin_seq=0))
    twin_off.tick()
    assert not np.allclose(seen_off.worlds[-1].q, q_real, atol=1e-3)


def _bp(pos, quat=(1.0, 0, 0, 0)):
    from realissim.protocol.messages import BodyPose

    return BodyPose(np.asarray(pos, float), np.asarray(quat, float))


def test_a_refused_reset_moves_nothing(twin, tmp_path):
    """A reset to a saved start with a pose off the table is refused before anything moves:
    the twin stays where it was, not at the start state."""
    twin.tick({})
    saved = tmp_path / "starts.npz"
    twin.save(saved)
    twin.load(saved)
    twin.apply_reset(ResetRequest({"tblock": _bp([0.60, -0.10, 0.0])}))
    before = twin.pose()
    with pytest.raises(CommandError, match="outside the scene") as refused:
        twin.apply_reset(ResetRequest({"tblock": _bp([9.0, 0.0, 0.0])}, start=0))
    assert "quat" not in str(refused.value)  # the position is named, not the quaternion
    with pytest.raises(CommandError, match="out of range"):
        twin.apply_reset(ResetRequest({"tblock": _bp([0.5, 0.0, 0.0])}, start=7))
    after = twin.pose()
    for k in before:
        assert np.array_equal(before[k], after[k]), k


def test_reset_clamps_q_within_the_wire_tolerance_and_clears_the_trajectory_id(twin):
    """``q`` 5e-4 rad past a limit passes the wire's check and is held on the limit; the
    cancelled trajectory's id goes with it."""
    from realissim.protocol.limits import Q_MAX

    q0 = twin.scene.robot.q_init
    twin.apply_trajectory(Trajectory(np.column_stack([np.tile(q0, (4, 1)), np.linspace(0, 1, 4)]),
                                     1.0, id="abc"))
    assert twin.tick({}).state.traj_id == "abc"
    q = q0.copy()
    q[0] = Q_MAX[0] + 5e-4
    twin.apply_reset(ResetRequest.decode(ResetRequest(q=q).encode()))
    assert twin.pose()["q"][0] == pytest.approx(Q_MAX[0], abs=1e-6)
    st = twin.tick({}).state
    assert st.traj_id == "" and st.traj_index == -1 and st.traj_done


def test_reset_bounds_follow_the_ground_center():
    """A table centred away from the origin: a pose on it is taken, one as far on the other
    side of the origin is refused."""
    import dataclasses

    scene = load_scene("pusht")
    g = scene.ground
    moved = dataclasses.replace(scene, ground=dataclasses.replace(g, center=np.array([3.0, 0.0])))
    t = Twin(moved)
    t.apply_reset(ResetRequest({"tblock": _bp([3.5, 0.0, g.z])}))
    assert t.pose()["body_pos"][0][0] == pytest.approx(3.5)
    with pytest.raises(CommandError, match="outside the scene"):
        t.apply_reset(ResetRequest({"tblock": _bp([-2.5, 0.0, g.z])}))
