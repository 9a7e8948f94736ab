"""Visual-force correction: the twin converges to the pose the camera frames show."""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np
import pytest
import yaml

from realissim.protocol import request
from realissim.protocol.messages import (
    BodyPose,
    CameraFrame,
    Event,
    ResetRequest,
    State,
    Sync,
)
from realissim.protocol.poses import quat_to_rotvec, rotvec_to_quat
from realissim.twind.correction import VisualCorrector
from realissim.twind.correction.interface import WorldView
from realissim.twind.physics.mujoco_backend import MujocoPhysics
from realissim.twind.scene import (
    load_scene,
    parse_scene,
    quat_from_yaw,
    with_real_cameras,
    yaw_from_quat,
)
from realissim.twind.twin import Twin
from realissim.twind.views import SceneRenderer

from .conftest import Collector, Daemon, square_dilate

W, H = 96, 54  # small real cameras: warp's CPU device renders them in a few ms
TRUE_POS = np.array([0.55, 0.0, 0.0])


def small_scene_yaml() -> str:
    return with_real_cameras(load_scene("pusht").source, W, H)


@pytest.fixture(scope="module")
def scene():
    return parse_scene(small_scene_yaml())


@pytest.fixture(scope="module")
def truth_images(scene) -> np.ndarray:
    """What the real cameras see: the whole scene with the block at TRUE_POS, yaw 0."""
    phys = MujocoPhysics(scene)
    lp, lq = phys.link_poses()
    real = [c for c in scene.cameras if c.real]
    return SceneRenderer(scene, phys.model, phys.idx, real).render(lp[0], lq[0])


def displaced() -> ResetRequest:
    off = 0.02 * np.array([math.cos(0.7), math.sin(0.7), 0.0])
    return ResetRequest({"tblock": BodyPose(TRUE_POS + off, quat_from_yaw(np.deg2rad(10)))})


def pose_error(state) -> tuple[float, float]:
    p = state.bodies.pos[0]
    return (float(np.linalg.norm(p[:2] - TRUE_POS[:2])),
            abs(math.degrees(yaw_from_quat(state.bodies.quat[0]))))


def test_rotation_vector_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        v = rng.normal(size=3)
        v *= rng.uniform(0, 3.0) / np.linalg.norm(v)  # angles below pi are unique
        assert np.allclose(quat_to_rotvec(rotvec_to_quat(v)), v, atol=1e-9)


def pipelined(scene):
    return dataclasses.replace(scene, correction=dataclasses.replace(scene.correction,
                                                                     pipelined=True))


def run_in_process(scene, images, ticks, reset=None, brightness=1.0, noise=0.0,
                   drop_after=None, seed=0):
    """Online ticks of an in-process twin fed the given frames; returns the outputs."""
    twin = Twin(scene, mode="online")
    twin.corrector = VisualCorrector(scene, twin.physics.model, twin.physics.idx)
    if reset is not None:
        twin.apply_reset(reset)
    rng = np.random.default_rng(seed)
    real = [c for c in scene.cameras if c.real]
    outs = []
    for i in range(ticks):
        img = images.astype(np.float32) * brightness + rng.normal(0, noise, images.shape)
        img = np.clip(img, 0, 255).astype(np.uint8)
        for k, c in enumerate(real):
            if drop_after is not None and k == 0 and i >= drop_after:
                continue  # camera 0 stops sending
            twin.apply_frame(c.name, CameraFrame.from_image(img[k], i, time.time()))
        outs.append(twin.tick({}))
    return twin, outs


def test_robust_to_noise_and_brightness(scene, truth_images):
    _, outs = run_in_process(scene, truth_images, 90, displaced(), brightness=1.2, noise=8.0)
    dp, dyaw = pose_error(outs[-1].state)
    assert dp < 3e-3 and dyaw < 2.0, f"{dp * 1e3:.2f} mm, {dyaw:.2f} deg"
    gains = outs[-1].cameras["front"]["gain"]
    assert all(1.1 < g < 1.3 for g in gains), gains  # the 20 % exposure change was found


def test_online_appearance_refinement_learns_the_table_where_no_body_is(scene, truth_images):
    """correction.appearance_rate > 0: a slow lighting change on part of the table (12 %
    darker) is learnt into the static layer; the block, seen where the estimate is not yet,
    is not; tracking stays as good; rate 0 leaves the layer as modelled."""
    import dataclasses

    imgs = truth_images.astype(np.float32)
    stain = np.zeros(imgs.shape[:3], bool)
    stain[:, int(H * 0.55):int(H * 0.8), int(W * 0.05):int(W * 0.3)] = True
    imgs[stain] *= 0.88
    imgs = imgs.astype(np.uint8)
    res = {}
    for rate in (0.0, 0.1):
        sc = dataclasses.replace(scene, correction=dataclasses.replace(scene.correction,
                                                                       appearance_rate=rate))
        twin, outs = run_in_process(sc, imgs, 60, displaced())
        e = twin.corrector.estimator
        bg = e.r_dyn.bg.numpy().reshape(imgs.shape).astype(np.float64)
        mask = e.mask.numpy().reshape(imgs.shape[:3]) > 0
        gain = np.array([outs[-1].cameras[c.name]["gain"] for c in e.cams])[:, None, None, :]
        target = imgs.astype(np.float64) / 255.0 / gain
        sel = stain & mask
        assert sel.sum() > 50
        res[rate] = (float(np.abs(bg - target)[sel].mean()), pose_error(outs[-1].state), e)
    (err0, (dp0, dy0), _), (err1, (dp1, dy1), e1) = res[0.0], res[0.1]
    assert err1 < 0.25 * err0, (err0, err1)  # the stain is learnt
    assert dp1 < max(dp0, 1.5e-3) + 5e-4 and dy1 < max(dy0, 1.0) + 0.5, (dp0, dp1, dy0, dy1)
    # under the (estimated) block nothing is learnt: the residual there is exactly zero
    alpha = e1.r_dyn.out_alpha.numpy().reshape(imgs.shape[:3])
    resid = e1.bg_resid.numpy().reshape(imgs.shape)
    assert (alpha > 0.5).sum() > 20 and np.all(resid[alpha > 0.5] == 0.0)
    assert not hasattr(res[0.0][2], "bg_resid")  # off by default: no residual at all


def test_pipelined_correction_acts_one_tick_later_and_the_same(scene, truth_images):
    # open loop: the same frames and the same (held) twin pose into both correctors
    twin = Twin(scene, mode="online")
    twin.apply_reset(displaced())
    obs = twin.state.observe()
    world = WorldView(0.0, obs.q[0], obs.body_pos[0], obs.body_quat[0], obs.body_linvel[0],
                      obs.body_angvel[0], obs.link_pos[0], obs.link_quat[0])
    real = [c for c in scene.cameras if c.real]
    m, idx = twin.physics.model, twin.physics.idx
    ref, pipe = VisualCorrector(scene, m, idx), VisualCorrector(pipelined(scene), m, idx)
    wrenches: dict[str, list] = {"now": [], "pipe": []}
    estimates: dict[str, list] = {"now": [], "pipe": []}
    acted: dict[str, list] = {"now": [], "pipe": []}  # the frame whose refinement acts
    for i in range(12):
        frames = {c.name: CameraFrame.from_image(truth_images[k], i // 2, 100.0 + i // 2 / 30)
                  for k, c in enumerate(real)}  # a new frame every second tick
        for name, corr in (("now", ref), ("pipe", pipe)):
            c = corr.correct(frames, world, 100.0 + i / 60)
            wrenches[name].append(c.wrench)
            acted[name].append(c.cameras["front"].get("frame_stamp"))
            estimates[name].append(None if corr.estimate is None else corr.estimate.com)
        if i == 7:
            for corr in (ref, pipe):
                corr.reset()
    assert np.abs(wrenches["now"][0]).max() > 0  # the frame pulls at once without the pipeline
    for k in (0, 8):  # the first tick of an estimate: its result acts from the next tick
        assert np.abs(wrenches["pipe"][k]).max() == 0
    for k in list(range(7)) + list(range(8, 11)):
        np.testing.assert_array_equal(wrenches["pipe"][k + 1], wrenches["now"][k])
        np.testing.assert_array_equal(estimates["pipe"][k + 1], estimates["now"][k])
        assert acted["pipe"][k + 1] == acted["now"][k] is not None
    assert acted["pipe"][0] is None and acted["pipe"][8] is None
    # closed loop: the twin still converges to the frames' pose
    _, outs = run_in_process(pipelined(scene), truth_images, 90, displaced())
    dp, dyaw = pose_error(outs[-1].state)
    assert dp < 3e-3 and dyaw < 2.0, f"{dp * 1e3:.2f} mm, {dyaw:.2f} deg"


def test_camera_that_stops_is_ignored(scene, truth_images):
    twin, outs = run_in_process(scene, truth_images, 80, displaced(), drop_after=10)
    info = outs[-1].cameras
    assert info["front"]["used"] is False and info["front"]["age_ms"] > 500
    assert info["left"]["used"] and info["right"]["used"]
    for o in outs:
        assert np.isfinite(o.state.bodies.pos).all() and np.isfinite(twin.wrench).all()
    dp, dyaw = pose_error(outs[-1].state)
    assert dp < 3e-3 and dyaw < 2.0


def test_offline_mode_applies_no_force(scene, truth_images):
    twin = Twin(scene, mode="offline")
    twin.corrector = VisualCorrector(scene, twin.physics.model, twin.physics.idx)
    twin.apply_reset(displaced())
    real = [c for c in scene.cameras if c.real]
    for i in range(20):
        for k, c in enumerate(real):
            twin.apply_frame(c.name, CameraFrame.from_image(truth_images[k], i, time.time()))
        out = twin.tick({})
    assert np.all(twin.wrench == 0)
    assert pose_error(out.state)[0] > 0.019


class FramePublisher:
    """Publishes fixed images as the real cameras at ``rate`` Hz with fresh stamps."""

    def __init__(self, session, keys, cams, images, rate=30.0):
        self.pubs = [session.declare_publisher(keys.camera_rgb(c.name)) for c in cams]
        self.images, self.rate = images, rate
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self):
        seq = 0
        while not self.stop.wait(1.0 / self.rate):
            seq += 1
            for k, p in enumerate(self.pubs):
                p.put(CameraFrame.from_image(self.images[k], seq, time.time()).encode())

    def close(self):
        self.stop.set()
        self.thread.join()
        for p in self.pubs:
            p.undeclare()


def test_daemon_converges_to_frames_over_zenoh(tmp_path, scene, truth_images):
    path = tmp_path / "small.yaml"
    path.write_text(small_scene_yaml())
    d = Daemon(scene=str(path))
    s = d.client()
    pub = None
    try:
        d.wait_ready(s)
        states = Collector(s, d.keys.state, State.decode)
        syncs = Collector(s, d.keys.sync, Sync.decode)
        events = Collector(s, d.keys.events, Event.decode)
        real = [c for c in scene.cameras if c.real]
        # a frame of the wrong size is rejected with a reason, the tick goes on
        s.put(d.keys.camera_rgb("front"),
              CameraFrame.from_image(np.zeros((10, 10, 3), np.uint8), 1, time.time()).encode())
        events.wait_for(lambda e: e.kind == "rejected" and "10x10" in e.reason, 10)
        assert request(s, d.keys.ctl_reset, displaced())["ok"]
        pub = FramePublisher(s, d.keys, real, truth_images)
        t0 = states.wait_for(lambda m: True).sim_time
        m = states.wait_for(lambda m: m.sim_time > t0 + 2.5, 120)
        dp, dyaw = pose_error(m)
        assert dp < 3e-3 and dyaw < 2.0, f"converged to {dp * 1e3:.2f} mm, {dyaw:.2f} deg"
        sync = syncs.wait_for(lambda x: x.cameras and x.cameras["front"].get("used"), 10)
        assert set(sync.cameras) == {"front", "left", "right"}
        assert "error" in sync.cameras["front"] and "tblock" in sync.wrenches
        # once agreed, the twin stays put: drift under 1 mm over the next 1.5 s of sim
        m2 = states.wait_for(lambda x: x.sim_time > m.sim_time + 1.5, 120)
        drift = np.linalg.norm(m2.bodies.pos[0, :2] - m.bodies.pos[0, :2])
        assert drift < 1e-3, f"drifted {drift * 1e3:.2f} mm"
        for x in states.snapshot():
            assert np.isfinite(x.bodies.pos).all()
    finally:
        if pub is not None:
            pub.close()
        s.close()
        assert d.stop() == 0


def test_virtual_camera_renders_published(tmp_path):
    d = yaml.safe_load(small_scene_yaml())
    for c in d["cameras"]:
        if not c["real"]:
            c["width"], c["height"], c["rate"] = 64, 48, 10
    path = tmp_path / "renders.yaml"
    path.write_text(yaml.safe_dump(d))
    dm = Daemon("--renders", "on", "--mode", "offline", scene=str(path))
    s = dm.client()
    try:
        dm.wait_ready(s)
        top = Collector(s, dm.keys.render("top"), CameraFrame.decode)
        wrist = Collector(s, dm.keys.render("wrist"), CameraFrame.decode)
        f = top.wait_for(lambda m: True, 30)
        assert (f.width, f.height) == (64, 48) and f.state_seq > 0
        img = f.image()
        assert img.std() > 5  # a picture, not a blank frame
        w = wrist.wait_for(lambda m: True, 30)
        assert (w.width, w.height) == (64, 48)
        time.sleep(1.0)
        got = top.snapshot()
        seqs = [m.state_seq for m in got]
        # 10 Hz of a 60 Hz tick: the worker beside the tick renders the newest poses when a slot
        # comes and skips slots while it is busy, so a late render shifts one gap, not the rate
        # (on a loaded 2-core machine the median gap was once 6.5 ticks: within one tick)
        gaps = np.diff(seqs)
        assert len(seqs) >= 5 and np.all(gaps > 0) and 5 <= np.median(gaps) <= 7, seqs
        dt = np.median(np.diff([m.stamp for m in got]))
        assert 0.08 < dt < 0.125, f"renders every {dt * 1e3:.0f} ms, not 100"
    finally:
        s.close()
        assert dm.stop() == 0


def test_the_drawn_arm_and_a_margin_around_it_are_not_compared(scene):
    """The pixels where the twin draws the arm, and those within ``robot_margin`` of it, leave
    the compared mask; every other pixel keeps its place in it."""
    import dataclasses

    from realissim.twind.correction.estimator import PoseEstimator

    phys = MujocoPhysics(scene)
    lp, lq = phys.link_poses()

    def estimator(margin: float) -> tuple[PoseEstimator, np.ndarray]:
        sc = dataclasses.replace(scene, correction=dataclasses.replace(scene.correction,
                                                                       robot_margin=margin))
        e = PoseEstimator(sc, phys.model, phys.idx)
        e._stage_links(lp[0], lq[0])
        e._static_ops()
        return e, e.mask.numpy().reshape(e.C, e.H, e.W).copy()

    _, m0 = estimator(0.0)
    e, m1 = estimator(0.05)
    r = e.robot_margin_px
    assert r == round(0.05 * W) and r > 0
    cover, _, _ = e.r_static.forward(e.means_s, e.quats_s, e.w_scales_s, e.w_opac_s, e.w_arm_col)
    arm = cover.numpy()[..., 0] > 0.25
    assert arm.any(axis=(1, 2)).all(), "the arm is in view of every camera at its start pose"
    near = square_dilate(arm, r)
    assert not m1[near].any(), "a pixel of the arm or its margin is still compared"
    np.testing.assert_array_equal(m1[~near], m0[~near])
    assert m0[near].any()  # the margin took pixels the static layer had compared
    assert m1.mean() > 0.5 * m0.mean()  # and not the whole picture
