"""realissim-lab: calibration and projection, physics, robot interface, the process on Zenoh."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import dataclasses
import signal
import socket
import subprocess
import sys
import threading
import time

import mujoco
import numpy as np
import pytest

from realissim.clients.lab.config import LabConfigError, load_config, parse_config
from realissim.clients.lab.lab import Lab
from realissim.clients.lab.optics import project
from realissim.clients.lab.render import LabRenderer
from realissim.clients.lab.world import CommandError, build_spec, tblock_inertia
from realissim.protocol.codec import encode
from realissim.protocol.keys import Keys
from realissim.protocol.limits import Q_MAX
from realissim.protocol.messages import (
    BodyState,
    CameraFrame,
    CameraInfo,
    Event,
    JointState,
    LabTruth,
    State,
)
from realissim.protocol.session import open_session

SHIPPED = load_config()


def small(cfg=SHIPPED, w=96, h=54, **kw):
    """The shipped lab rendering small and fast (no shadows, no MSAA)."""
    cfg = cfg.with_overrides(width=w, height=h, shadows=False, **kw)
    return dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, msaa=0))


# ---------------------------------------------------------------- config
def test_calibration_is_the_twin_scene_cameras():
    from realissim.twind.scene import load_scene

    scene = load_scene("pusht")
    real = [c for c in scene.cameras if c.real]
    assert [c.name for c in real] == [c.name for c in SHIPPED.cameras]
    for tc in real:
        lc = SHIPPED.camera(tc.name)
        assert (lc.width, lc.height) == (tc.width, tc.height)
        np.testing.assert_allclose(lc.K, tc.K, atol=1e-6)
        np.testing.assert_allclose(lc.T_world_cam, tc.T, atol=1e-8)


@pytest.mark.parametrize("edit, needle", [
    (("block:", "block:\n  colour: [1, 0, 0]"), "block.colour: unknown field"),
    (("intrinsics: [259.3325871411, 259.3325871411, 240.0, 135.0]",
      "intrinsics: [-1, 259.3, 240.0, 135.0]"), "cameras[0].intrinsics: fx and fy"),
    (("- [1.0, 0.0, 0.0, 0.0]", "- [1.0, 0.5, 0.0, 0.0]"), "cameras[0].T_world_cam: rotation"),
    (("mass: 0.30", "mass: -0.3"), "block.mass"),
    (("q_init: [-0.365,", "q_init: [-3.5,"), "robot.q_init: outside the Franka joint limits"),
    (("pixel_noise: 0.0 ", "pixel_noise: -2 "), "gap.pixel_noise"),
])
def test_bad_config_names_the_field(edit, needle):
    text = load_text()
    assert edit[0] in text
    with pytest.raises(LabConfigError) as e:
        parse_config(text.replace(edit[0], edit[1], 1))
    assert needle in str(e.value)


def load_text() -> str:
    from importlib import resources

    return resources.files("realissim.clients.lab").joinpath("pusht_lab.yaml").read_text()


def test_overrides_rescale_intrinsics_and_check_gap():
    cfg = SHIPPED.with_overrides(width=240, height=135, fps=12, cameras=["left"])
    (c,) = cfg.cameras
    assert (c.name, c.width, c.height, cfg.render.fps) == ("left", 240, 135, 12.0)
    # the image edge (u = -0.5 and W - 0.5) stays the edge: cx 240 -> 119.75
    assert c.K[0, 0] == pytest.approx(SHIPPED.camera("left").K[0, 0] / 2)
    assert c.K[0, 2] == pytest.approx(119.75) and c.K[1, 2] == pytest.approx(67.25)
    with pytest.raises(LabConfigError, match="gap.mass_scale"):
        SHIPPED.with_overrides(mass_scale=0.0)
    with pytest.raises(KeyError, match="no lab camera 'top'"):
        SHIPPED.with_overrides(cameras=["top"])


# ---------------------------------------------------------------- optics
def pinhole_disc(cal, centre, radius) -> np.ndarray:
    """Pixels whose centre's pinhole ray (OpenCV: pixel centres at integers) hits a sphere."""
    v, u = np.mgrid[0:cal.height, 0:cal.width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cal.K).T
    rays = rays @ cal.T_world_cam[:3, :3].T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    oc = cal.T_world_cam[:3, 3] - centre
    b = rays @ oc
    return b * b - (oc @ oc - radius**2) >= 0


def test_projection_matches_pinhole_model():
    # a camera with an off-centre principal point and non-square pixels, plus the real ones
    odd = dataclasses.replace(SHIPPED.camera("front").resized(320, 180), name="odd")
    odd.K[0, 0] *= 1.15
    odd.K[0, 2] += 19.3
    odd.K[1, 2] -= 12.1
    cfg = small(SHIPPED, 320, 180)
    cfg = dataclasses.replace(cfg, cameras=(*cfg.cameras, odd))
    spec = build_spec(cfg)
    pts = np.array([[0.50, 0.05, 0.02], [0.62, -0.12, 0.04], [0.40, 0.15, 0.10],
                    [0.70, 0.10, 0.015]])
    radius = 0.012
    for i, p in enumerate(pts):
        spec.worldbody.add_geom(name=f"marker{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                size=[radius, 0, 0], pos=p, contype=0, conaffinity=0, group=2)
    m = spec.compile()
    d = mujoco.MjData(m)
    d.qpos[:7] = cfg.robot.q_init
    d.qpos[7:10] = [0.3, 0.5, 0.0]  # move the block out of the way
    d.qpos[10] = 1.0
    mujoco.mj_forward(m, d)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"marker{i}") for i in range(len(pts))]
    checked = 0
    with LabRenderer(m, cfg.cameras) as r:
        for cal in cfg.cameras:
            seg = r.render_geom_ids(d, cal.name)
            uv = project(cal.K, cal.T_world_cam, pts)
            for i, gid in enumerate(ids):
                vs, us = np.nonzero(seg == gid)
                want = pinhole_disc(cal, pts[i], radius)
                if len(us) < 0.9 * want.sum():  # (partly) hidden by the robot in this view
                    continue
                # the disc sits where the pinhole model puts the marker...
                assert np.hypot(us.mean() - uv[i, 0], vs.mean() - uv[i, 1]) < 0.5
                # ...and covers the pixels whose pinhole rays hit it, but for a boundary
                # pixel or two of the tessellated sphere; half a pixel off would flip ~8
                vw, uw = np.nonzero(want)
                assert np.hypot(us.mean() - uw.mean(), vs.mean() - vw.mean()) < 0.2, (
                    cal.name, i)
                assert ((seg == gid) ^ want).sum() <= 2, (cal.name, i)
                checked += 1
    assert checked >= 12


def test_rendered_block_is_where_truth_projects():
    with Lab(small(w=120, h=68)) as lab:
        lab.step(50)
        pos, _ = lab.world.block_pose()
        for cam in lab.camera_names:
            img = lab.render(cam).astype(int)
            # the block is the reddest thing in the room
            red = (img[..., 0] - np.maximum(img[..., 1], img[..., 2])) > 60
            vs, us = np.nonzero(red)
            assert len(us) > 30, cam
            cal = lab.cfg.camera(cam)
            centre = pos + np.array([0.0, -0.018, 0.0125])  # centre of mass of the T
            u, v = project(cal.K, cal.T_world_cam, centre)
            assert np.hypot(us.mean() - u, vs.mean() - v) < 4.0, cam


# ---------------------------------------------------------------- physics and robot
def test_block_inertia_is_a_uniform_t():
    b = SHIPPED.block
    com, inertia = tblock_inertia(b, 0.3)
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="t")
    body.add_freejoint()
    vol = (b.bar[0] * b.bar[1] + b.stem[0] * b.stem[1]) * b.height
    for (sx, sy), cy in ((b.bar, b.bar[1] / 2), (b.stem, -b.stem[1] / 2)):
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2, sy / 2, b.height / 2],
                      pos=[0, cy, b.height / 2], density=0.3 / vol)
    m = spec.compile()
    assert m.body_mass[1] == pytest.approx(0.3)
    np.testing.assert_allclose(m.body_ipos[1], com, atol=1e-9)
    np.testing.assert_allclose(np.sort(m.body_inertia[1]), np.sort(np.linalg.eigvalsh(inertia)),
                               rtol=1e-6)


def test_tool_tip_agrees_with_twin_kinematics():
    from realissim.policy.kinematics import PandaKinematics
    from realissim.twind.scene import load_scene

    scene = load_scene("pusht")
    kin = PandaKinematics.from_scene(scene)
    lab = Lab(SHIPPED)
    rng = np.random.default_rng(1)
    for q in [SHIPPED.robot.q_init, *(SHIPPED.robot.q_init + rng.uniform(-0.3, 0.3, (3, 7)))]:
        lab.world.data.qpos[:7] = q
        np.testing.assert_allclose(lab.world.tip_position(), kin.tip(q), atol=1e-6)
    lab.world.reset()
    np.testing.assert_allclose(lab.world.tip_position(), [0.42, -0.18, 0.06], atol=1e-3)


def test_block_rests_then_moves_when_pushed():
    from realissim.policy.kinematics import PandaKinematics, polyline
    from realissim.twind.scene import load_scene

    lab = Lab(SHIPPED)
    lab.step(400)
    b = lab.world.bodies()
    assert abs(b.pos[0, 2]) < 5e-4  # resting on the table top, not sinking or floating
    assert np.linalg.norm(b.linvel) < 1e-4 and np.linalg.norm(b.angvel) < 1e-3
    assert abs(b.quat[0, 0]) > 1 - 1e-6
    np.testing.assert_allclose(b.pos[0, :2], SHIPPED.block.init_xy, atol=1e-5)

    scene = load_scene("pusht")
    kin = PandaKinematics.from_scene(scene)
    q0 = SHIPPED.robot.q_init
    # behind the stem's end (y = -0.15), down to mid-height, then 0.12 m along +y
    path = np.array([kin.tip(q0), [0.55, -0.21, 0.06], [0.55, -0.21, 0.013],
                     [0.55, -0.09, 0.013]])
    qs = kin.solve_path(polyline(path, 120), q0)
    s = np.linspace(0, 1, len(qs))
    n = 3000  # 0.1 m/s
    worst = 0.0
    for k in range(n):
        q = np.array([np.interp((k + 1) / n, s, qs[:, j]) for j in range(7)])
        lab.set_target(q)
        lab.step(1)
        if k % 100 == 0:
            worst = max(worst, float(np.linalg.norm(lab.world.tip_position() - kin.tip(q))))
    lab.step(500)
    b = lab.world.bodies()
    assert worst < 0.01  # the tip follows the commanded path
    dy = b.pos[0, 1] - SHIPPED.block.init_xy[1]
    assert 0.05 < dy < 0.09  # contact at y_tip = -0.162, tip stops at -0.09
    assert abs(b.pos[0, 0] - SHIPPED.block.init_xy[0]) < 0.01
    assert abs(b.pos[0, 2]) < 5e-4 and abs(b.quat[0, 0]) > 0.99  # still flat on the table
    assert np.linalg.norm(b.linvel) < 1e-3  # friction stopped it


def test_controller_tracks_and_refuses_bad_targets():
    lab = Lab(SHIPPED)
    q0 = SHIPPED.robot.q_init.copy()
    goal = q0 + np.array([0.1, -0.05, 0.05, 0.1, -0.1, 0.1, 0.15])
    lab.set_target(goal)
    lab.step(800)
    q, dq = lab.joint_state()
    assert np.abs(q - goal).max() < 2e-3 and np.abs(dq).max() < 0.05
    for bad, why in [(np.full(7, np.nan), "NaN"), (np.zeros(6), "needs 7 values"),
                     (np.where(np.arange(7) == 3, Q_MAX[3] + 0.05, goal), "joint 4 target"),
                     (goal + np.where(np.arange(7) == 0, 0.5, 0.0), "discontinuous")]:
        with pytest.raises(CommandError, match=why):
            lab.set_target(bad)
    np.testing.assert_array_equal(lab.world.target[0], goal)  # refused ones change nothing


def test_gap_knobs_change_the_world():
    base = Lab(small(w=64, h=36))
    gap = Lab(small(w=64, h=36, block_offset=(0.02, -0.03, 30.0), mass_scale=2.0,
                    friction_scale=0.5, pixel_noise=8.0, light_scale=0.4))
    p0, _ = base.world.block_pose()
    p1, quat = gap.world.block_pose()
    np.testing.assert_allclose(p1[:2] - p0[:2], [0.02, -0.03], atol=1e-12)
    assert 2 * np.degrees(np.arctan2(quat[3], quat[0])) == pytest.approx(30.0)
    bid = base.world.block_body
    assert gap.world.model.body_mass[bid] == pytest.approx(2 * base.world.model.body_mass[bid])
    tb = mujoco.mj_name2id(base.world.model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    assert gap.world.model.geom_friction[tb, 0] == pytest.approx(
        0.5 * base.world.model.geom_friction[tb, 0])
    a, b = base.render("front").astype(float), gap.render("front").astype(float)
    b2 = gap.render("front").astype(float)
    assert b.mean() < 0.8 * a.mean()  # dimmer light
    assert np.abs(b2 - b).mean() > 2.0  # fresh noise every frame
    base.close()
    gap.close()


# ---------------------------------------------------------------- the process
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Inbox:
    """Collects decoded messages per key from real subscriptions."""

    def __init__(self, session, subs: dict):
        self.lock = threading.Lock()
        self.msgs: dict[str, list] = {k: [] for k in subs}
        self.handles = [session.declare_subscriber(k, self._cb(k, cls)) for k, cls in subs.items()]

    def _cb(self, key, cls):
        def on(sample):
            msg = cls.decode(sample.payload.to_bytes())
            with self.lock:
                self.msgs[key].append((str(sample.key_expr), time.monotonic(), msg))
        return on

    def get(self, key) -> list:
        with self.lock:
            return list(self.msgs[key])

    def wait(self, key, pred, timeout=30.0, what=""):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred(self.get(key)):
                return self.get(key)
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what or key}")

    def close(self):
        for h in self.handles:
            h.undeclare()


def start_lab(port: int, twin: str, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "realissim.clients.lab.main", "--connect",
           f"tcp/127.0.0.1:{port}", "--twin", twin, "--width", "64", "--height", "36",
           "--no-shadows", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def stop_lab(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        return -9, out
    return proc.returncode, out


@pytest.fixture
def router():
    port = free_port()
    s = open_session("router", listen=[f"tcp/127.0.0.1:{port}"])
    yield s, port
    s.close()


def test_lab_process_real_time(router):
    session, port = router
    keys = Keys("labrt")
    cams = [c.name for c in SHIPPED.cameras]
    inbox = Inbox(session, {keys.camera_rgb_all: CameraFrame, keys.camera_info_all: CameraInfo,
                            keys.lab_truth: LabTruth, keys.lab_robot_state: JointState,
                            keys.events: Event})
    proc = start_lab(port, keys.twin, "--fps", "10", "--id", "t1")
    try:
        frames = inbox.wait(keys.camera_rgb_all, lambda m: all(
            sum(k == keys.camera_rgb(c) for k, _, _ in m) >= 3 for c in cams), 60, "frames")
        for c in cams:
            mine = [f for k, _, f in frames if k == keys.camera_rgb(c)]
            assert all((f.width, f.height, f.encoding) == (64, 36, "rgb8") for f in mine)
            assert all(f.image().shape == (36, 64, 3) for f in mine)
            st = [f.stamp for f in mine]
            sim = [f.sim_time for f in mine]
            assert np.all(np.diff(st) > 0) and np.all(np.diff(sim) > 0)
            assert abs(st[-1] - time.time()) < 5.0  # wall-clock capture stamps
        infos = inbox.wait(keys.camera_info_all, lambda m: {k for k, _, _ in m} >= {
            keys.camera_info(c) for c in cams}, 10, "camera infos")
        info = next(i for k, _, i in infos if k == keys.camera_info("front"))
        assert (info.width, info.height) == (64, 36)
        np.testing.assert_allclose(info.T_world_cam, SHIPPED.camera("front").T_world_cam)
        truth = inbox.wait(keys.lab_truth, lambda m: len(m) >= 20, 10, "truth")
        t = [m.sim_time for _, _, m in truth]
        assert np.all(np.diff(t) > 0) and np.median(np.diff(t)) == pytest.approx(0.01, abs=2e-3)
        assert truth[-1][2].bodies.names == ["tblock"]
        np.testing.assert_allclose(truth[-1][2].bodies.pos[0, :2], SHIPPED.block.init_xy,
                                   atol=1e-4)
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get(keys.alive_all, timeout=3)]
        assert keys.alive("lab", "t1") in tokens
        # the lab's cameras are published through the real cameras' wire: they are present
        assert {keys.alive("camera", c) for c in cams} <= set(tokens)

        # follow a joint command stream: joint 1 and 4 ramp by +0.15 rad over 0.5 s
        pub = session.declare_publisher(keys.lab_robot_cmd)
        q0 = SHIPPED.robot.q_init
        goal = q0 + np.array([0.15, 0, 0, 0.15, 0, 0, 0])
        for i in range(51):
            q = q0 + (goal - q0) * i / 50
            pub.put(JointState(i, time.time(), q, np.zeros(7)).encode())
            time.sleep(0.01)

        def converged(m):
            return bool(m) and np.abs(m[-1][2].q - goal).max() < 2e-3
        inbox.wait(keys.lab_robot_state, converged, 15, "measured q to reach the target")

        # malformed, out-of-limit and discontinuous commands: events, and nothing moves
        bad_q = goal.copy()
        bad_q[3] = 0.5
        jump = goal + np.array([0, 0, 0.6, 0, 0, 0, 0])
        pub.put(b"\x93not-a-joint-state")
        pub.put(JointState(60, time.time(), bad_q, np.zeros(7)).encode())
        pub.put(JointState(61, time.time(), jump, np.zeros(7)).encode())
        ev = inbox.wait(keys.events, lambda m: sum(e.kind == "rejected" for _, _, e in m) >= 3,
                        10, "three rejection events")
        reasons = [e.reason for _, _, e in ev if e.kind == "rejected"]
        assert all(r.startswith("lab/robot/cmd:") for r in reasons)
        assert any("not valid msgpack" in r for r in reasons)
        assert any("joint 4" in r and "Franka limit" in r for r in reasons)
        assert any("discontinuous" in r for r in reasons)

        # a version that is an array, a bool or a float is a rejection with a reason too
        good = JointState(62, time.time(), goal, np.zeros(7)).to_wire()
        for v in (np.array([1]), True, 1.0):
            pub.put(encode({**good, "v": v}))
        ev = inbox.wait(keys.events, lambda m: sum(
            "'v' must be an integer" in e.reason for _, _, e in m) >= 3, 10, "version rejections")
        # a flood of bad commands: few events, few log lines, the rest counted and reported
        for _ in range(500):
            pub.put(b"\x93not-a-joint-state")
        summary = inbox.wait(keys.events, lambda m: any(e.kind == "suppressed" for _, _, e in m),
                             15, "the suppressed-events report")
        rejected = [e for _, _, e in summary if e.kind == "rejected"]
        assert len(rejected) <= 6 + 20  # the earlier ones, then one kind's burst allowance
        report = next(e for _, _, e in summary if e.kind == "suppressed")
        published_flood = sum("not valid msgpack" in e.reason for e in rejected) - 1
        noted = sum(e.detail.get("suppressed_before", 0) for e in rejected)
        assert noted + report.detail["suppressed"]["rejected"] + published_flood == 500
        n_frames = len(inbox.get(keys.camera_rgb_all))
        n_state = len(inbox.get(keys.lab_robot_state))
        time.sleep(1.0)
        assert proc.poll() is None  # still running
        assert len(inbox.get(keys.camera_rgb_all)) > n_frames
        assert len(inbox.get(keys.lab_robot_state)) > n_state + 100  # ~1 kHz
        assert np.abs(inbox.get(keys.lab_robot_state)[-1][2].q - goal).max() < 2e-3
        pub.undeclare()
    finally:
        code, out = stop_lab(proc)
        inbox.close()
    assert code == 0, out
    assert "lab stopped" in out
    assert "Traceback" not in out, out
    assert out.count("rejected: ") <= 6 + 20, "every rejection was logged: the log floods"


def test_real_time_lab_starts_its_clock_once_the_cameras_render(router):
    """A renderer that takes seconds to build (warp's modules and BVH on a fresh GPU machine)
    must not run the world meanwhile: no robot state before the cameras can render, then an
    unbroken ~1 kHz stream and no clock slip (the follower stops on a lab state 0.5 s old)."""
    from realissim.clients.lab.node import LabNode

    session, _ = router
    node = LabNode(session, small(), twin="labslow")
    opened: list[float] = []
    real_open = node.cameras.open

    def slow_open():
        time.sleep(1.5)
        real_open()
        opened.append(time.time())

    node.cameras.open = slow_open
    stamps: list[float] = []
    sub = session.declare_subscriber(node.keys.lab_robot_state,
                                     lambda s: stamps.append(time.time()))
    stop = threading.Event()
    t = threading.Thread(target=node.run, args=(stop, 3.0))
    t0 = time.time()
    t.start()
    t.join(30)
    sub.undeclare()
    node.close()
    assert not t.is_alive() and node.failure is None
    assert opened and stamps
    assert stamps[0] >= opened[0] - 0.05, "the world ran before its cameras could render"
    assert np.diff(stamps).max() < 0.25
    assert node.stats.slips == 0
    # the world's clock counted from the cameras being ready, not from the start
    assert node.world.time < 3.0 - (opened[0] - t0) + 0.3


def make_state(seq: int, t: float) -> State:
    z = np.zeros(7)
    bodies = BodyState(["tblock"], np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)),
                       np.zeros((1, 3)))
    return State(seq, t, time.time(), "online", z, z, z, bodies)


def test_lab_process_lockstep(router):
    session, port = router
    keys = Keys("labls")
    inbox = Inbox(session, {keys.camera_rgb_all: CameraFrame, keys.lab_truth: LabTruth,
                            keys.lab_robot_state: JointState})
    proc = start_lab(port, keys.twin, "--lockstep", "--fps", "20", "--frame-latency", "0.12",
                     "--cameras", "front,right")
    pub = session.declare_publisher(keys.state)
    try:
        inbox.wait(keys.lab_robot_state, lambda m: len(m) > 0, 60, "the lab to come up")
        time.sleep(0.5)  # the lab's subscription to state reaches the router
        sent = []  # (twin time, lab states seen when it was sent)
        for k in range(0, 61):  # 1 s of twin ticks at 60 Hz
            t = k / 60
            before = len(inbox.get(keys.lab_robot_state))
            pub.put(make_state(k, t).encode())
            sent.append(t)
            # the lab answers every processed tick with a state: that is our lockstep ack
            inbox.wait(keys.lab_robot_state, lambda m, b=before: len(m) > b, 20, f"ack of {t}")
        truth = inbox.wait(keys.lab_truth, lambda m: m[-1][2].sim_time >= 0.99, 10, "truth")
        time.sleep(0.3)
    finally:
        pub.undeclare()
        code, out = stop_lab(proc, signal.SIGINT)
        inbox.close()
    assert code == 0, out
    assert "lab stopped" in out
    assert "Traceback" not in out, out
    assert out.count("rejected: ") <= 6 + 20, "every rejection was logged: the log floods"
    frames = inbox.get(keys.camera_rgb_all)
    for cam in ("front", "right"):
        sim = np.array([f.sim_time for k, _, f in frames if k == keys.camera_rgb(cam)])
        # frames every 1/20 s of twin time, published 0.12 s of twin time later: the ones
        # captured after 0.88 s are still waiting when the twin stops at 1.0 s
        expect = np.arange(0, 0.85 + 1e-9, 0.05)
        np.testing.assert_allclose(sim, expect, atol=1.5e-3)
    assert not any(k == keys.camera_rgb("left") for k, _, _ in frames)
    t = np.array([m.sim_time for _, _, m in truth])
    assert np.all(np.diff(t) > 0) and t[-1] == pytest.approx(1.0, abs=0.011)
