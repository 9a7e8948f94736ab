"""The correction's device path: kernels against the host formulas, graph replay, fallbacks."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest
import warp as wp

from realissim.protocol.messages import BodyPose, CameraFrame, ResetRequest
from realissim.protocol.poses import quat_conj, quat_to_rotvec, rotvec_to_quat
from realissim.twind.correction import VisualCorrector
from realissim.twind.correction import kernels as ck
from realissim.twind.correction.estimator import InputLayout, OutputLayout, PoseEstimator
from realissim.twind.physics.mujoco_backend import MujocoPhysics
from realissim.twind.render.gaussians import quat_mul
from realissim.twind.render.rasterizer import Rasterizer
from realissim.twind.scene import load_scene, parse_scene, quat_from_yaw, with_real_cameras
from realissim.twind.twin import Twin
from realissim.twind.views import SceneRenderer

from .conftest import square_dilate

W, H = 96, 54
# the corrector on every warp device here: CPU always, CUDA too when the machine has one
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
TRUST_M, TRUST_RAD = PoseEstimator.TRUST_M, PoseEstimator.TRUST_RAD


@pytest.fixture(scope="module")
def scene():
    return parse_scene(with_real_cameras(load_scene("pusht").source, W, H))


@pytest.fixture(scope="module")
def images(scene) -> np.ndarray:
    phys = MujocoPhysics(scene)
    lp, lq = phys.link_poses()
    return SceneRenderer(scene, phys.model, phys.idx,
                         [c for c in scene.cameras if c.real]).render(lp[0], lq[0])


# ---------------------------------------------------------------- host reference
def trust_ref(com, quat, tcom, tquat, mask):
    d = (com - tcom) * mask[:3]
    n = np.linalg.norm(d)
    com = tcom + (d if n <= TRUST_M else d * (TRUST_M / n))
    r = quat_to_rotvec(quat_mul(quat, quat_conj(tquat))) * mask[3:]
    a = np.linalg.norm(r)
    if a > TRUST_RAD:
        r *= TRUST_RAD / a
    return com, quat_mul(rotvec_to_quat(r), tquat)


def adam_ref(g, m, v, com, quat, lr, t, b1=0.6, b2=0.9):
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    step = lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + 1e-12)
    step = np.where(np.abs(g) > 0, step, 0.0)
    q = quat_mul(rotvec_to_quat(-step[3:]), quat)
    return m, v, com - step[:3], q / np.linalg.norm(q)


def random_quat(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def f32(a, dtype):
    return wp.array(np.asarray(a, np.float32), dtype=dtype, device="cpu")


def test_adam_and_trust_kernels_match_the_host_formulas():
    rng = np.random.default_rng(3)
    nb = 4
    tcom = rng.normal(size=(nb, 3)) * 0.3
    tquat = np.array([random_quat(rng) for _ in range(nb)])
    # estimates near and far (beyond the 4 cm / 25 deg trust region) from the twin
    com = tcom + rng.normal(size=(nb, 3)) * np.array([[0.005], [0.1], [0.01], [0.2]])
    quat = np.array([quat_mul(rotvec_to_quat(rng.normal(size=3) * s), q)
                     for s, q in zip((0.05, 1.0, 0.2, 2.0), tquat)])
    mask = np.array([[1, 1, 1, 1, 1, 1], [1, 1, 0, 0, 0, 1]] * 2, dtype=np.float64)
    grad = rng.normal(size=(nb, 6))
    grad[0, 2] = 0.0  # a DOF without gradient must not move
    m0, v0 = rng.normal(size=(nb, 6)) * 0.1, rng.uniform(0.1, 1.0, size=(nb, 6))
    lr = np.array([2e-3] * 3 + [2e-2] * 3)
    t = 2
    e_com, e_quat = f32(com, wp.vec3), f32(quat, wp.vec4)
    a_m, a_v = f32(m0, float), f32(v0, float)
    flags = wp.zeros(1, dtype=int, device="cpu")
    wp.launch(ck.adam_step, dim=nb, device="cpu",
              inputs=[f32(grad, float), f32(mask, float), f32(lr, float), 0.6, 0.9,
                      1 - 0.6**t, 1 - 0.9**t, a_m, a_v, e_com, e_quat, f32(tcom, wp.vec3),
                      f32(tquat, wp.vec4), TRUST_M, TRUST_RAD, flags])
    assert flags.numpy()[0] == 0
    for b in range(nb):
        m, v, c, q = adam_ref(grad[b] * mask[b], m0[b], v0[b], com[b], quat[b], lr, t)
        c, q = trust_ref(c, q, tcom[b], tquat[b], mask[b])
        assert np.allclose(a_m.numpy()[b], m, atol=1e-6) and np.allclose(a_v.numpy()[b], v,
                                                                          atol=1e-6)
        assert np.allclose(e_com.numpy()[b], c, atol=2e-6), (b, e_com.numpy()[b], c)
        qd = e_quat.numpy()[b]
        assert min(np.abs(qd - q).max(), np.abs(qd + q).max()) < 2e-6, (b, qd, q)
    # the far estimates were clipped onto the trust region's boundary
    d = np.linalg.norm(e_com.numpy() - tcom, axis=1)
    assert abs(d[1] - TRUST_M) < 1e-6 and abs(d[3] - TRUST_M) < 1e-6


def test_non_finite_gradient_raises_the_flag_and_keeps_the_estimate():
    com, quat = np.array([[0.5, 0.0, 0.02]]), np.array([[1.0, 0.0, 0.0, 0.0]])
    grad = np.zeros((1, 6))
    grad[0, 4] = np.nan  # even in a masked DOF: NaN * 0 is still NaN
    e_com, e_quat = f32(com, wp.vec3), f32(quat, wp.vec4)
    flags = wp.zeros(1, dtype=int, device="cpu")
    wp.launch(ck.adam_step, dim=1, device="cpu",
              inputs=[f32(grad, float), f32([[1, 1, 0, 0, 0, 1]], float),
                      f32([1e-3] * 6, float), 0.6, 0.9, 0.4, 0.1,
                      wp.zeros((1, 6), dtype=float, device="cpu"),
                      wp.zeros((1, 6), dtype=float, device="cpu"), e_com, e_quat,
                      f32(com, wp.vec3), f32(quat, wp.vec4), TRUST_M, TRUST_RAD, flags])
    assert flags.numpy()[0] == 1
    assert np.allclose(e_com.numpy(), com) and np.allclose(e_quat.numpy(), quat)


def test_frames_convert_like_numpy():
    img = np.random.default_rng(0).integers(0, 256, size=(2, 5, 7, 3), dtype=np.uint8)
    obs = wp.zeros(2 * 35, dtype=wp.vec3, device="cpu")
    scale = float(np.float32(1 / 255))
    wp.launch(ck.frames_to_float, dim=70, device="cpu",
              inputs=[wp.array(img.reshape(-1), dtype=wp.uint8, device="cpu"), scale],
              outputs=[obs])
    ref = img.astype(np.float32) * np.float32(1 / 255)
    assert np.array_equal(obs.numpy().reshape(ref.shape), ref)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["l1", "l2", "huber"])
def test_photometric_loss_and_exposure_sums_match_numpy(kind, device):
    REDUCE_THREADS, _gain_sums, _photometric = ck.REDUCE_THREADS, ck.gain_sums, ck.photometric
    rng = np.random.default_rng(7)
    C, npix, huber = 2, 3001, 0.05  # npix not a multiple of the reduction width
    render, obs = rng.uniform(0, 1, (C, npix, 3)), rng.uniform(0, 1, (C, npix, 3))
    mask = (rng.uniform(size=(C, npix)) > 0.3).astype(float)
    gain, weight = rng.uniform(0.7, 1.3, (C, 3)), np.array([1.0, 0.5])

    def dev(a, dtype):
        return wp.array(np.asarray(a, np.float32).reshape(-1, *([3] if dtype is wp.vec3 else [])),
                        dtype=dtype, device=device)

    r_w, o_w, m_w = dev(render, wp.vec3), dev(obs, wp.vec3), dev(mask, float)
    ro, rr = (wp.zeros((C, 3), dtype=float, device=device) for _ in "ab")
    wp.launch(_gain_sums, dim=(C, REDUCE_THREADS), device=device, inputs=[r_w, o_w, npix, m_w],
              outputs=[ro, rr])
    rm = render * mask[..., None]
    assert np.allclose(ro.numpy(), (rm * obs).sum(1), rtol=1e-4)
    assert np.allclose(rr.numpy(), (rm * rm).sum(1), rtol=1e-4)

    grad = wp.zeros(C * npix, dtype=wp.vec3, device=device)
    loss = wp.zeros(C, dtype=float, device=device)
    wp.launch(_photometric, dim=(C, REDUCE_THREADS), device=device,
              inputs=[r_w, o_w, npix, m_w, wp.array(gain.astype(np.float32), dtype=float,
                                                    device=device),
                      wp.array(weight.astype(np.float32), dtype=float, device=device),
                      PoseEstimator.LOSSES[kind], huber], outputs=[grad, loss])
    e = gain[:, None] * render - obs
    if kind == "l1":
        val, g = np.abs(e), gain[:, None] * np.sign(e)
    elif kind == "l2":
        val, g = e * e, 2 * gain[:, None] * e
    else:
        small = np.abs(e) < huber
        val = np.where(small, 0.5 * e * e / huber, np.abs(e) - 0.5 * huber)
        g = gain[:, None] * np.where(small, e / huber, np.sign(e))
    ref_loss = (mask[..., None] * val).sum((1, 2)) / npix
    ref_grad = g * (weight[:, None] * mask / npix)[..., None]
    assert np.allclose(loss.numpy(), ref_loss, rtol=1e-4)

    # float32 may put an |error| within a rounding of the Huber threshold on the other side
    sure = np.abs(np.abs(e) - huber) > 1e-5 if kind == "huber" else np.ones(e.shape, bool)
    assert np.allclose(grad.numpy().reshape(C, npix, 3)[sure], ref_grad[sure], rtol=1e-4,
                       atol=1e-8)  # float32 cancellation where the error is ~0


def test_tick_layouts_name_what_the_kernels_read_and_write():
    rng = np.random.default_rng(5)
    nb, C = 2, 3
    li, lo = InputLayout(nb, C), OutputLayout(nb, C)
    weights = np.array([1.0, 0.0, 1.0])
    tcom = rng.normal(size=(nb, 3))
    tquat = np.array([random_quat(rng) for _ in range(nb)])
    weight = wp.zeros(C, dtype=float, device="cpu")
    twin_com, est_com = (wp.zeros(nb, dtype=wp.vec3, device="cpu") for _ in "ab")
    twin_quat, est_quat = (wp.zeros(nb, dtype=wp.vec4, device="cpu") for _ in "ab")
    adam_m, adam_v = (f32(np.ones((nb, 6)), float) for _ in "ab")
    flags = wp.zeros(1, dtype=int, device="cpu")
    wp.launch(ck.begin_tick, dim=1, device="cpu",
              inputs=[f32(li.pack(weights, tcom, tquat, True), float), C, nb, li.com, li.quat,
                      li.init, weight, twin_com, twin_quat, est_com, est_quat, adam_m, adam_v,
                      f32(np.ones((nb, 6)), float), TRUST_M, TRUST_RAD, flags])
    assert np.array_equal(weight.numpy(), weights)
    assert np.allclose(twin_com.numpy(), tcom, atol=1e-6)
    assert np.allclose(twin_quat.numpy(), tquat, atol=1e-6)
    # init: the estimate restarts from the twin with fresh Adam moments
    assert np.allclose(est_com.numpy(), tcom, atol=1e-6) and not adam_m.numpy().any()

    loss, gain = rng.uniform(size=C), rng.uniform(0.5, 2.0, size=(C, 3))
    out = wp.zeros(lo.size, dtype=float, device="cpu")
    wp.launch(ck.pack_tick, dim=1, device="cpu",
              inputs=[f32(tcom * 2, wp.vec3), f32(tquat[::-1], wp.vec4), f32(loss, float),
                      f32(gain, float), wp.array([1], dtype=int, device="cpu"),
                      wp.array([0], dtype=int, device="cpu"),
                      wp.array([3], dtype=int, device="cpu"), nb, C, lo.com, lo.quat, lo.loss,
                      lo.gain, lo.flags], outputs=[out])
    r = lo.read(out.numpy().astype(np.float64))
    assert np.allclose(r.est_com, tcom * 2, atol=1e-6)
    assert np.allclose(r.est_quat, tquat[::-1], atol=1e-6)
    assert np.allclose(r.losses, loss, atol=1e-6) and np.allclose(r.gains, gain, atol=1e-6)
    assert (r.nonfinite, r.overflow_dyn, r.overflow_static) == (True, False, True)


# ---------------------------------------------------------------- the corrector
def displaced() -> ResetRequest:
    off = 0.015 * np.array([math.cos(0.7), math.sin(0.7), 0.0])
    return ResetRequest({"tblock": BodyPose(np.array([0.55, 0.0, 0.0]) + off,
                                            quat_from_yaw(np.deg2rad(8)))})


def make_twin(scene, graphs: bool, device: str = "cpu") -> tuple[Twin, PoseEstimator]:
    """A twin whose corrector uses the capturable rasterizer; ``graphs`` replays the
    per-tick work as captured graphs (warp captures on its CPU device too). Returns the
    twin and its corrector's device estimator."""
    twin = Twin(scene, mode="online")
    # fixed-capacity rasterizers (no read-back of the overlap counts) either way
    c = VisualCorrector(scene, twin.physics.model, twin.physics.idx, device=device,
                        graphs=True)
    c.estimator._use_graphs = graphs
    twin.corrector = c
    twin.apply_reset(displaced())
    return twin, c.estimator


def run(twin, scene, images, ticks, ticks_out: list | None = None) -> np.ndarray:
    """Ticks with new frames on two of every three (the others only hold the estimate);
    the tick outputs are appended to ``ticks_out``."""
    real = [c for c in scene.cameras if c.real]
    out = []
    for i in range(ticks):
        if i % 3 != 2:
            for k, c in enumerate(real):
                twin.apply_frame(c.name, CameraFrame.from_image(images[k], i, time.time()))
        t = twin.tick({})
        if ticks_out is not None:
            ticks_out.append(t)
        e = twin.corrector.estimate
        out.append(np.r_[e.com[0], e.quat[0], twin.wrench.ravel()])
    return np.array(out)


@pytest.mark.parametrize("device", DEVICES)
def test_graph_replay_matches_plain_launches(scene, images, device):
    plain_twin, _ = make_twin(scene, graphs=False, device=device)
    graph_twin, c = make_twin(scene, graphs=True, device=device)
    a = run(plain_twin, scene, images, 9)
    b = run(graph_twin, scene, images, 9)
    assert set(c._graphs) == {"refine_static", "refine", "hold"} and c._use_graphs
    # the estimate moved (the replays did work on fresh inputs) and as launched: exactly
    # on the CPU; on CUDA the gradient atomics sum in a varying order
    assert np.linalg.norm(a[-1, :3] - a[0, :3]) > 1e-4
    if device == "cpu":
        assert np.array_equal(a, b)
    else:
        assert np.allclose(a[:, :7], b[:, :7], atol=1e-5), np.abs(a - b).max(axis=0)
        assert np.allclose(a[:, 7:], b[:, 7:], rtol=1e-3, atol=1e-3)


def test_capture_failure_falls_back_to_launches(scene, images, monkeypatch, caplog):
    def broken(*args, **kw):
        raise RuntimeError("capture not supported here")

    twin, c = make_twin(scene, graphs=True)
    monkeypatch.setattr(wp, "ScopedCapture", broken)
    with caplog.at_level(logging.WARNING, logger="realissim.twind.correction"):
        out = run(twin, scene, images, 2)
    assert "capture failed" in caplog.text and "not supported" in caplog.text
    assert not c._use_graphs and not c._graphs
    assert np.isfinite(out).all() and np.linalg.norm(out[-1, :3] - out[0, :3]) > 0


def static_reference(c: VisualCorrector, lp: np.ndarray, lq: np.ndarray) -> tuple:
    """The static layer drawn from numpy-posed Gaussians by the plain rasterizer."""
    from realissim.twind.render.gaussians import world_gaussians
    from realissim.twind.render.rasterizer import rasterize

    s = c.static_idx
    sub = type(c.g)(**{k: (v[s] if isinstance(v, np.ndarray) and len(v) == len(c.g) else v)
                       for k, v in vars(c.g).items()})
    means, quats = world_gaussians(sub, lp, lq)
    views, Ks = np.linalg.inv(c.Ts), c.r_dyn.Ks.numpy()
    rgb, alpha, depth = rasterize(means, quats, c.g.scale[s], c.g.opacity[s], c.g.color[s],
                                  views, Ks, c.W, c.H, device="cpu")
    covered = alpha > 0.5
    r = c.robot_margin_px
    if r > 0:  # the arm, drawn alone, and a square of r pixels around it are left out
        arm_col = c.w_arm_col.numpy()
        cover, _, _ = rasterize(means, quats, c.g.scale[s], c.g.opacity[s], arm_col, views, Ks,
                                c.W, c.H, device="cpu")
        covered &= ~square_dilate(cover[..., 0] > 0.25, r)
    return rgb, covered


@pytest.mark.parametrize("device", DEVICES)
def test_static_layer_is_posed_on_the_device_and_follows_the_robot(scene, images, device):
    import dataclasses

    # with a margin around the drawn arm: its pixels leave the mask inside the graph too
    scene = dataclasses.replace(scene, correction=dataclasses.replace(scene.correction,
                                                                      robot_margin=0.02))
    twin, c = make_twin(scene, graphs=True, device=device)
    assert c.robot_margin_px == 2
    run(twin, scene, images, 1)
    lp, lq = twin.physics.link_poses()
    rgb, covered = static_reference(c, lp[0], lq[0])
    bg = c.r_dyn.bg.numpy().reshape(rgb.shape).copy()  # on the CPU numpy() is a view
    tol = 1e-4 if device == "cpu" else 2e-3  # CUDA's exp and FMAs round differently
    assert np.abs(bg - rgb).max() < tol
    differ = (c.mask.numpy().reshape(covered.shape) > 0.5) != covered
    assert differ.mean() <= (0 if device == "cpu" else 1e-3)
    # the robot moves: the next refinement redraws the layer (and only then)
    q = twin.physics.state().q[0].copy()
    q[0] += 0.3
    q[3] += 0.2
    twin.physics.set_state(0, q=q)
    twin.state.traj.hold(0, q)
    run(twin, scene, images, 1)
    lp2, lq2 = twin.physics.link_poses()
    rgb2, _ = static_reference(c, lp2[0], lq2[0])
    bg2 = c.r_dyn.bg.numpy().reshape(rgb.shape)
    assert np.abs(bg2 - bg).max() > 0.1  # the arm is somewhere else in the images
    assert np.abs(bg2 - rgb2).max() < tol


@pytest.mark.parametrize("which", ["r_dyn", "r_static"])
def test_overflow_grows_either_capacity(scene, images, caplog, which):
    twin, c = make_twin(scene, graphs=True)
    old = getattr(c, which)
    small = Rasterizer(old.G, c.C, c.W, c.H, capacity=16, capturable=True, device=c.device)
    small.set_cameras(old.viewmats, old.Ks)
    setattr(c, which, small)
    with caplog.at_level(logging.WARNING, logger="realissim.twind.correction"):
        run(twin, scene, images, 1)
    need = small.num_intersections()
    assert need > 16 and "exceeded the capacity 16" in caplog.text
    new = getattr(c, which)
    assert new is not small and new.capacity >= 2 * need and not c._graphs
    run(twin, scene, images, 1)
    assert not new.overflowed()


def test_camera_mask_rectangles_and_image(tmp_path):
    import cv2

    from realissim.twind.correction.masks import camera_mask
    from realissim.twind.scene import CameraMask

    m = camera_mask(CameraMask(ignore=[(0.0, 0.0, 0.5, 0.25)]), 8, 4)
    assert m[0, :4].sum() == 0 and m[0, 4:].all() and m[1:].all()
    img = np.full((40, 80), 255, np.uint8)
    img[:, 60:] = 0  # the right quarter is ignored
    cv2.imwrite(str(tmp_path / "m.png"), img)
    m = camera_mask(CameraMask(image=str(tmp_path / "m.png")), 8, 4)
    assert m[:, :6].all() and not m[:, 6:].any()


@pytest.mark.parametrize("device", DEVICES)
def test_masked_pixels_do_not_count(scene, images, device):
    """A person in a masked region of one camera changes neither its loss nor the estimate."""
    import copy

    from realissim.twind.scene import CameraMask

    masked = copy.deepcopy(scene)
    masked.correction.masks = {"front": CameraMask(ignore=[(0.3, 0.3, 0.8, 0.9)])}
    spoiled = images.copy()
    v0, v1, u0, u1 = int(0.3 * H) + 1, int(0.9 * H) - 1, int(0.3 * W) + 1, int(0.8 * W) - 1
    spoiled[0, v0:v1, u0:u1] = np.random.default_rng(0).integers(0, 256, (v1 - v0, u1 - u0, 3))
    out = {}
    for name, sc, imgs in (("clean", masked, images), ("spoiled", masked, spoiled),
                           ("unmasked", scene, spoiled)):
        twin, c = make_twin(sc, graphs=True, device=device)
        ticks: list = []
        run(twin, sc, imgs, 3, ticks)
        out[name] = (ticks[-1].cameras["front"]["error"], twin.corrector.estimate.com[0].copy())
    assert out["spoiled"][0] == pytest.approx(out["clean"][0], rel=1e-4, abs=1e-7)
    assert np.allclose(out["spoiled"][1], out["clean"][1], atol=1e-6)
    assert out["unmasked"][0] > 1.5 * out["clean"][0]  # the same frames count when unmasked
