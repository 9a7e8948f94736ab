"""Physics backends: world independence, MuJoCo vs mujoco-warp agreement, forces, tracking.

mujoco-warp runs on warp's CPU device here (the GPU path is the same code); its
kernels compile once per machine (~40 s cold, cached under ~/.cache/warp).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import warp as wp

from realissim.policy.kinematics import PandaKinematics
from realissim.protocol.limits import Q_MAX, Q_MIN
from realissim.twind.physics import BACKENDS, make_physics
from realissim.twind.physics.model import build_model
from realissim.twind.physics.mujoco_backend import MujocoPhysics, quat_rotate
from realissim.twind.physics.warp_backend import BUFFER_OVERFLOWS, WarpPhysics, contact_capacity
from realissim.twind.scene import load_scene, quat_from_yaw, yaw_from_quat

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING


@pytest.fixture(scope="module")
def scene():
    return load_scene("pusht")


def new(scene, backend: str, nworld: int = 1):
    return make_physics(scene, backend, nworld, device="cpu")


@pytest.fixture(scope="module")
def push_q(scene) -> np.ndarray:
    """Joint targets, one per tick, of a 2 s push: lower the pusher to 1.2 cm in front of
    the T's stem and sweep it 14 cm along +y through the stem (slightly off its axis)."""
    kin = PandaKinematics.from_scene(scene)
    q0 = scene.robot.q_init
    x, z = 0.56, 0.012
    keys = [(0.0, kin.tip(q0)), (0.3, [x, -0.24, 0.06]), (0.6, [x, -0.24, z]),
            (1.8, [x, -0.10, z]), (2.0, [x, -0.10, z])]
    ts = np.array([k[0] for k in keys])
    ps = np.array([k[1] for k in keys], dtype=np.float64)
    rate = scene.physics.rate
    out, q = [], q0.copy()
    for i in range(int(round(2.0 * rate))):
        t = (i + 1) / rate
        p = np.array([np.interp(t, ts, ps[:, c]) for c in range(3)])
        q, err = kin.solve(p, q)
        assert err < 1e-3, f"IK failed at t={t:.3f}: {err:.4f} m"
        out.append(q)
    return np.array(out)


def run_push(scene, backend: str, push_q: np.ndarray):
    """One world through the push; block positions per tick and the final state."""
    p = new(scene, backend)
    pos = []
    for q in push_q:
        p.step(q)
        pos.append(p.state().body_pos[0, 0])
    return p, np.array(pos)


@pytest.fixture(scope="module")
def pushes(scene, push_q):
    return {b: run_push(scene, b, push_q) for b in BACKENDS}


# ---------------------------------------------------------------- factory
def test_make_physics_builds_each_backend(scene):
    for name, cls in (("mujoco", MujocoPhysics), ("mujoco-warp", WarpPhysics)):
        p = new(scene, name, 3)
        assert isinstance(p, cls) and p.name == name
        assert p.nworld == 3 and p.nbody == len(scene.bodies)
        s = p.state()
        assert s.q.shape == (3, 7) and s.body_pos.shape == (3, 1, 3)
        np.testing.assert_allclose(s.q[2], scene.robot.q_init, atol=1e-6)
        np.testing.assert_allclose(s.body_pos[1, 0], scene.bodies[0].init.pos, atol=1e-6)
    with pytest.raises(ValueError, match="unknown physics backend 'bullet'.*mujoco-warp"):
        make_physics(scene, "bullet")


# ---------------------------------------------------------------- (a) independence
@pytest.mark.parametrize("backend", BACKENDS)
def test_worlds_step_independently(scene, backend, push_q, pushes):
    q0 = scene.robot.q_init
    two = new(scene, backend, 2)
    wrench = np.zeros((2, 1, 6))
    start = two.state()
    for i, q in enumerate(push_q):
        # world 1: other joint targets and, for half a second, a push + twist on its block
        wrench[1, 0] = [1.8, -1.0, 0.0, 0.0, 0.0, 0.2] if 20 <= i < 50 else 0.0
        two.step(np.stack([q, q0 + 0.15 * math.sin(i / 15.0)]), wrench)
    s = two.state()
    one, one_pos = pushes[backend]
    ref = one.state()
    exact = backend == "mujoco"
    for f in ("q", "qd", "body_pos", "body_quat", "body_linvel", "body_angvel"):
        a, b = getattr(s, f)[0], getattr(ref, f)[0]
        if exact:
            np.testing.assert_array_equal(a, b, err_msg=f)
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6, err_msg=f)
    # ... while world 1 did follow its own inputs
    moved = s.body_pos[1, 0] - start.body_pos[1, 0]
    assert moved[0] > 0.05 and moved[1] < -0.02, moved
    assert np.abs(s.q[1] - s.q[0]).max() > 0.05


def test_c_engine_tick_is_its_substeps_of_mj_step_threaded_or_not(scene, push_q):
    """A C-engine tick (substeps in one mj_step call, worlds over a thread pool or not) is
    bit for bit `substeps` plain mj_step calls and a kinematics pass per world."""
    import copy

    import mujoco

    threaded, serial = MujocoPhysics(scene, 4, threads=2), MujocoPhysics(scene, 4, threads=1)
    assert threaded.threads == 2 and serial.threads == 1
    ref = [copy.copy(d) for d in serial.datas]
    q0 = scene.robot.q_init
    for i, q in enumerate(push_q[:40]):
        qs = np.stack([q, q0, q0 + 0.1 * math.sin(i / 9.0), q])
        threaded.step(qs)
        serial.step(qs)
        for w, d in enumerate(ref):
            d.ctrl[:] = qs[w]
            for _ in range(scene.physics.substeps):
                mujoco.mj_step(serial.model, d)
            mujoco.mj_kinematics(serial.model, d)
    for a, b, r in zip(threaded.datas, serial.datas, ref):
        for f in ("qpos", "qvel", "qacc_warmstart", "xpos", "xquat"):
            np.testing.assert_array_equal(getattr(a, f), getattr(r, f), err_msg=f)
            np.testing.assert_array_equal(getattr(b, f), getattr(r, f), err_msg=f)
    assert not np.array_equal(ref[0].qpos, ref[1].qpos)  # the worlds did move apart
    threaded.close()


# ---------------------------------------------------------------- (b) agreement
def test_scripted_push_agrees_between_backends(scene, pushes):
    (mj, a), (mw, b) = pushes["mujoco"], pushes["mujoco-warp"]
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    gap = np.linalg.norm(a - b, axis=1)
    assert gap.max() < 0.005, f"block positions differ by up to {gap.max() * 1000:.1f} mm"
    init = scene.bodies[0].init.pos
    for name, traj, p in (("mujoco", a, mj), ("mujoco-warp", b, mw)):
        assert np.linalg.norm(traj[-1, :2] - init[:2]) >= 0.02, f"{name}: block did not move"
        assert np.abs(traj[:, 2]).max() < 0.003, f"{name}: block left the table plane"
        s = p.state()
        up = quat_rotate(s.body_quat[0, 0], np.array([0.0, 0.0, 1.0]))
        assert up[2] > 0.999, f"{name}: block tipped over"
        for f in s.__dataclass_fields__:
            assert np.all(np.isfinite(getattr(s, f))), f"{name}: {f} not finite"
    assert (mw.overflow() & BUFFER_OVERFLOWS).max() == 0
    tool = mj.idx.tool_body
    (pa, _), (pb, qb) = mj.link_poses(), mw.link_poses()
    assert np.linalg.norm(pa[0, tool] - pb[0, tool]) < 0.002
    # warp's link poses are those of the tick's end, consistent with state()
    s = mw.state()
    blk = mw.idx.body_ids[0]
    np.testing.assert_allclose(pb[0, blk], s.body_pos[0, 0], atol=1e-6)
    np.testing.assert_allclose(qb[0, blk], s.body_quat[0, 0], atol=1e-6)


# ---------------------------------------------------------------- (c) external force
@pytest.mark.parametrize("backend", BACKENDS)
def test_force_on_block_moves_it_along_the_force(scene, backend):
    body = scene.bodies[0]
    mu = max(body.friction, scene.ground.friction)
    f_fric = mu * body.mass * 9.81
    d = np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    p = new(scene, backend, 2)
    wrench = np.zeros((2, 1, 6))
    wrench[0, 0, :3] = 2.0 * d  # above friction (1.23 N)
    wrench[1, 0, :3] = 0.7 * f_fric * d  # below it: static friction holds
    start = p.state().body_pos[:, 0]
    ticks = 15
    for _ in range(ticks):
        p.step(scene.robot.q_init, wrench)
    moved = p.state().body_pos[:, 0] - start
    t = ticks / scene.physics.rate
    expected = 0.5 * (2.0 - f_fric) / body.mass * t**2
    dist = np.linalg.norm(moved[0])
    cos = moved[0] @ d / dist
    assert cos > math.cos(math.radians(3)), f"moved {moved[0]} not along {d}"
    assert abs(dist - expected) < 0.25 * expected, (dist, expected)
    assert np.linalg.norm(moved[1]) < 0.002, f"sub-friction force slid the block: {moved[1]}"


@pytest.mark.parametrize("backend", BACKENDS)
def test_body_velocities_are_com_and_world_frame(scene, backend):
    """linvel is the centre of mass's velocity, angvel world-frame: check by differences."""
    p = new(scene, backend)
    ipos = p.model.body_ipos[p.idx.body_ids[0]]
    wrench = np.array([[[1.5, 0.5, 0.0, 0.0, 0.0, 0.1]]])  # slide and spin
    states = []
    for _ in range(9):
        p.step(scene.robot.q_init, wrench)
        states.append(p.state())
    a, s, c = states[-3:]
    dt = 1.0 / scene.physics.rate

    def com(st):
        return st.body_pos[0, 0] + quat_rotate(st.body_quat[0, 0], ipos)

    # horizontal only: the spinning block rocks a little on its spheres
    v_fd = ((com(c) - com(a)) / (2 * dt))[:2]
    w = s.body_angvel[0, 0]
    assert w[2] > 2.0 and np.abs(w[:2]).max() < 1.0, w
    np.testing.assert_allclose(s.body_linvel[0, 0, :2], v_fd, atol=0.03)
    # the body origin moves differently from the COM while spinning: the test can tell
    v_origin = ((c.body_pos[0, 0] - a.body_pos[0, 0]) / (2 * dt))[:2]
    assert np.linalg.norm(v_origin - v_fd) > 0.06
    dyaw = yaw_from_quat(c.body_quat[0, 0]) - yaw_from_quat(a.body_quat[0, 0])
    assert abs(w[2] - dyaw / (2 * dt)) < 0.1 * w[2]


# ---------------------------------------------------------------- (d) tracking
@pytest.mark.parametrize("backend", BACKENDS)
def test_robot_tracks_joint_target(scene, backend):
    q_des = scene.robot.q_init + np.array([0.25, -0.2, 0.15, 0.3, -0.2, -0.25, 0.4])
    assert np.all((q_des > Q_MIN) & (q_des < Q_MAX))
    p = new(scene, backend)
    for _ in range(int(scene.physics.rate)):  # 1 s
        p.step(q_des)
    s = p.state()
    err = np.abs(s.q[0] - q_des)
    assert err.max() < 1e-2, err
    assert np.abs(s.qd[0]).max() < 0.05


# ---------------------------------------------------------------- mujoco-warp specifics
def test_warp_graph_replay_equals_plain_launches(scene, push_q):
    graph, plain = (WarpPhysics(scene, 2, device="cpu", graph=g) for g in (True, False))
    wrench = np.zeros((2, 1, 6))
    wrench[1, 0, :3] = [2.0, 0.0, 0.0]
    for q in push_q[:6]:
        graph.step(q, wrench)
        plain.step(q, wrench)
    a, b = graph.state(), plain.state()
    for f in a.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert np.abs(a.body_pos[1, 0, 0] - a.body_pos[0, 0, 0]) > 1e-4


def test_warp_contact_buffers_hold_the_scene_and_overflow_is_reported(scene):
    m, _ = build_model(scene)
    # the block's two boxes: 8 points each on the plane and 8 each against the pusher,
    # plus 4 pusher-plane points
    assert scene.bodies[0].collision == "shape"
    assert contact_capacity(m) == (2 * 16 + 4, 3 * (2 * 16 + 4) + 7)
    spheres = dataclasses.replace(scene, bodies=[dataclasses.replace(scene.bodies[0],
                                                                     collision="spheres")])
    m, _ = build_model(spheres)
    k = len(scene.bodies[0].spheres)
    # every sphere on the plane and touching the pusher, plus 4 pusher-plane points
    assert contact_capacity(m) == (2 * k + 4, 3 * (2 * k + 4) + 7)
    small = WarpPhysics(scene, 2, device="cpu", njmax=16)
    small.step(scene.robot.q_init)
    assert np.all(small.overflow() & BUFFER_OVERFLOWS)


def test_warp_set_state_reset_and_device_inputs(scene):
    p = WarpPhysics(scene, 2, device="cpu")
    q_new = scene.robot.q_init + 0.1
    pos = np.array([[0.6, 0.1, 0.0]])
    quat = quat_from_yaw(math.radians(30))[None] * 3.0  # normalised by set_state
    for _ in range(3):
        p.step(scene.robot.q_init)
    before = p.state()
    p.set_state(1, q=q_new, body_pos=pos, body_quat=quat)
    s = p.state()
    np.testing.assert_allclose(s.q[1], q_new, atol=1e-6)
    np.testing.assert_allclose(s.body_pos[1], pos, atol=1e-6)
    np.testing.assert_allclose(s.body_quat[1, 0], quat[0] / 3.0, atol=1e-6)
    assert np.all(s.qd[1] == 0) and np.all(s.body_linvel[1] == 0)
    np.testing.assert_array_equal(s.q[0], before.q[0])  # the other world is untouched
    xpos, xquat = p.link_poses()
    np.testing.assert_allclose(xpos[1, p.idx.body_ids[0]], pos[0], atol=1e-6)
    np.testing.assert_allclose(xquat[1, p.idx.body_ids[0]], quat[0] / 3.0, atol=1e-6)
    p.reset(1)
    s = p.state()
    assert s.time[1] == 0.0 and s.time[0] > 0.0
    assert p.data.time.numpy()[1] == 0.0 and p.data.time.numpy()[0] > 0.0
    np.testing.assert_allclose(s.q[1], scene.robot.q_init, atol=1e-6)
    np.testing.assert_allclose(s.body_pos[1, 0], scene.bodies[0].init.pos, atol=1e-6)
    # inputs already on the device give the same tick as numpy inputs
    twin = WarpPhysics(scene, 2, device="cpu")
    q = np.stack([scene.robot.q_init, q_new]).astype(np.float32)
    w = np.zeros((2, 1, 6), np.float32)
    w[0, 0, 1] = 3.0
    a = WarpPhysics(scene, 2, device="cpu")
    for _ in range(4):
        a.step(q, w)
        twin.step(wp.array(q, device="cpu"), wp.array(w, device="cpu"))
    np.testing.assert_array_equal(a.state().body_pos, twin.state().body_pos)
    np.testing.assert_array_equal(a.state().q, twin.state().q)


@pytest.mark.parametrize("backend", ["mujoco", "mujoco-warp"])
def test_a_snapshot_holds_its_tick_or_refuses_to_be_read(scene, backend, push_q):
    p = new(scene, backend, 2)
    for q in push_q[:40]:  # into contact: a warm start and velocities worth copying
        p.step(q)
    at, exact, links = p.state(), p.get_exact(), p.link_poses()
    snap = p.snapshot()
    p.step(push_q[40])
    if not snap.copies:  # the C engine steps synchronously: its snapshot is its live state
        with pytest.raises(RuntimeError, match="changed"):
            snap.state()
        return
    # read after the next tick was launched, it is still the tick it was taken at
    later = p.snapshot()
    got = snap.state()
    for f in ("time", "q", "qd", "body_pos", "body_quat", "body_linvel", "body_angvel"):
        np.testing.assert_array_equal(getattr(got, f), getattr(at, f))
    np.testing.assert_array_equal(snap.exact(), exact)
    for a, b in zip(snap.link_poses(), links):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(later.state().q, at.q)  # the tick after really moved
    np.testing.assert_array_equal(later.exact(), p.get_exact())
    p.snapshot()  # a third one reuses the first one's buffers
    with pytest.raises(RuntimeError, match="reused"):
        snap.state()
    later.state()  # the one before is still readable


def test_warp_rejects_bad_input(scene):
    p = WarpPhysics(scene, 2, device="cpu")
    with pytest.raises(ValueError, match="q_des: expected shape"):
        p.step(np.zeros((3, 7)))
    with pytest.raises(ValueError, match="q_des: contains NaN"):
        p.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="wrench: expected shape"):
        p.step(scene.robot.q_init, np.zeros((3, 1, 6)))
    with pytest.raises(ValueError, match="wrench: expected a float32 warp array"):
        p.step(scene.robot.q_init, wp.zeros((2, 1, 6), dtype=wp.float64, device="cpu"))
    with pytest.raises(IndexError, match="world 2 out of range"):
        p.set_state(2, q=scene.robot.q_init)
    with pytest.raises(ValueError, match="body_quat: zero quaternion"):
        p.set_state(0, body_quat=np.zeros((1, 4)))
    with pytest.raises(ValueError, match="body_pos: expected shape"):
        p.set_state(0, body_pos=np.zeros(2))
    with pytest.raises(ValueError, match="nworld must be a positive integer"):
        WarpPhysics(scene, 0, device="cpu")
    with pytest.raises(ValueError, match="device 'cuda:7'"):
        WarpPhysics(scene, 1, device="cuda:7")
    p.step(scene.robot.q_init)  # still usable after rejected calls
    assert np.all(np.isfinite(p.state().q))
