"""The lab's two renderers: mujoco-warp's ray tracer against MuJoCo's OpenGL, same cameras.

Both draw the lab's own model through its true calibration; they must agree on where
the block is (silhouette within a pixel, centroid within a pixel) and on the look
(region colours), also when the look is changed. Small images, warp on its CPU device.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import dataclasses
import math
import signal
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest

from realissim.clients.lab.config import LabConfigError, LightCfg, load_config, parse_config
from realissim.clients.lab.lab import Lab
from realissim.clients.lab.optics import project
from realissim.clients.lab.render import OpenGLRenderer, make_renderer
from realissim.clients.lab.render_warp import WarpRenderer, sensor_intrinsics
from realissim.clients.lab.world import LabWorld, build_spec
from realissim.protocol.keys import Keys
from realissim.protocol.messages import CameraFrame
from realissim.protocol.session import open_session

from .conftest import Collector, free_port

W, H = 160, 90
SHIPPED = load_config()
BASE = SHIPPED.with_overrides(width=W, height=H)  # shadows and MSAA on: the lab's real look


def changed_look(cfg):
    """Other lights (narrow spot, a second shadow caster), a grainier blue table, a green T."""
    lights = (LightCfg(pos=np.array([0.3, 0.7, 1.2]), target=np.array([0.55, 0.0, 0.0]),
                       diffuse=0.9, specular=0.5, castshadow=True, cutoff_deg=30.0),
              LightCfg(pos=np.array([1.2, -0.5, 1.0]), target=np.array([0.4, 0.0, 0.0]),
                       diffuse=0.4, specular=0.1, castshadow=True, cutoff_deg=70.0))
    return dataclasses.replace(
        cfg, lights=lights, ambient=0.1,
        table=dataclasses.replace(cfg.table, grain=0.3, color=(0.35, 0.45, 0.6)),
        block=dataclasses.replace(cfg.block, color=(0.2, 0.7, 0.3), specular=0.8))


def both(cfg):
    world = LabWorld(cfg)
    m = world.model
    return world, WarpRenderer(m, cfg.cameras, device="cpu"), OpenGLRenderer(m, cfg.cameras)


def dilate(mask: np.ndarray) -> np.ndarray:
    """The mask grown by one pixel in the 8-neighbourhood."""
    p = np.pad(mask, 1)
    out = np.zeros_like(mask)
    for dv in range(3):
        for du in range(3):
            out |= p[dv:dv + mask.shape[0], du:du + mask.shape[1]]
    return out


def place_block(world: LabWorld, x: float, y: float, yaw_deg: float) -> None:
    world.set_block_pose((x, y), math.radians(yaw_deg))
    mujoco.mj_camlight(world.model, world.data)


# ---------------------------------------------------------------- calibration
def pinhole_disc(cal, centre, radius) -> np.ndarray:
    """Pixels whose centre's pinhole ray (OpenCV: pixel centres at integers) hits a sphere."""
    v, u = np.mgrid[0:cal.height, 0:cal.width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cal.K).T
    rays = rays @ cal.T_world_cam[:3, :3].T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    oc = cal.T_world_cam[:3, 3] - centre
    b = rays @ oc
    return b * b - (oc @ oc - radius**2) >= 0


def test_warp_rays_follow_the_pinhole_model():
    # an off-centre principal point and non-square pixels, plus the real cameras
    odd = dataclasses.replace(SHIPPED.camera("front").resized(W, H), name="odd")
    odd.K[0, 0] *= 1.15
    odd.K[0, 2] += 9.3
    odd.K[1, 2] -= 6.1
    cfg = dataclasses.replace(BASE, cameras=(*BASE.cameras, odd))
    spec = build_spec(cfg)
    pts = np.array([[0.50, 0.05, 0.02], [0.62, -0.12, 0.04], [0.40, 0.15, 0.10],
                    [0.70, 0.10, 0.015]])
    radius = 0.02
    for i, p in enumerate(pts):
        spec.worldbody.add_geom(name=f"marker{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                size=[radius, 0, 0], pos=p, contype=0, conaffinity=0, group=2)
    m = spec.compile()
    d = mujoco.MjData(m)
    d.qpos[:7] = cfg.robot.q_init
    d.qpos[7:11] = [0.3, 0.5, 0.0, 1.0]  # the block out of the way
    mujoco.mj_forward(m, d)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"marker{i}") for i in range(len(pts))]
    checked = 0
    with WarpRenderer(m, cfg.cameras, device="cpu") as r:
        for cal in cfg.cameras:
            seg = r.render_geom_ids(d, cal.name)
            uv = project(cal.K, cal.T_world_cam, pts)
            for i, gid in enumerate(ids):
                got = seg == gid
                want = pinhole_disc(cal, pts[i], radius)
                if got.sum() < 0.9 * want.sum():  # (partly) hidden by the robot in this view
                    continue
                vs, us = np.nonzero(got)
                assert np.hypot(us.mean() - uv[i, 0], vs.mean() - uv[i, 1]) < 0.5, (cal.name, i)
                # a traced sphere is exact: at most a grazing pixel or two may flip
                assert (got ^ want).sum() <= 2, (cal.name, i)
                checked += 1
    assert checked >= 12


def test_sensor_intrinsics_refuses_skew_and_centres_the_principal_point():
    K = SHIPPED.camera("front").K
    size, intr = sensor_intrinsics(K, 480, 270)
    np.testing.assert_allclose(size, [480, 270])
    # OpenCV's (240, 135) is half a pixel right of and below the image centre (239.5, 134.5)
    np.testing.assert_allclose(intr, [K[0, 0], K[1, 1], -0.5, -0.5])
    skew = K.copy()
    skew[0, 1] = 1.0
    with pytest.raises(ValueError, match="skew"):
        sensor_intrinsics(skew, 480, 270)


# ---------------------------------------------------------------- the block's silhouette
@pytest.mark.parametrize("pose", [None, (0.48, 0.09, 37.0), (0.62, -0.1, -120.0)])
def test_renderers_agree_on_the_block_silhouette(pose):
    world, warp, gl = both(BASE)
    try:
        if pose is not None:
            place_block(world, *pose)
        d, m = world.data, world.model
        block = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{BASE.block.name}_visual")
        for cal in BASE.cameras:
            a = warp.render_geom_ids(d, cal.name) == block
            b = gl.render_geom_ids(d, cal.name) == block
            assert a.sum() > 40 and b.sum() > 40, cal.name
            # every pixel of one silhouette lies within one pixel of the other
            assert not (a & ~dilate(b)).any() and not (b & ~dilate(a)).any(), cal.name
            assert (a & b).sum() / (a | b).sum() > 0.9, cal.name
            ca, cb = np.argwhere(a).mean(0), np.argwhere(b).mean(0)
            assert np.hypot(*(ca - cb)) < 1.0, (cal.name, ca, cb)
            # the same from the colour images (the block is the reddest thing in the room;
            # faces turned from the lights fall under the threshold in both)
            ra, rb = (img.astype(int) for img in (warp.render(d, cal.name),
                                                  gl.render(d, cal.name)))
            red_a = (ra[..., 0] - np.maximum(ra[..., 1], ra[..., 2])) > 60
            red_b = (rb[..., 0] - np.maximum(rb[..., 1], rb[..., 2])) > 60
            assert red_a.sum() > 0.6 * a.sum() and red_b.sum() > 0.6 * b.sum(), cal.name
            da, db = np.argwhere(red_a).mean(0), np.argwhere(red_b).mean(0)
            assert np.hypot(*(da - db)) < 1.0, (cal.name, da, db)
    finally:
        gl.close()
        warp.close()


# ---------------------------------------------------------------- the look
def region_means(world, r, cal) -> dict[str, np.ndarray]:
    m, d = world.model, world.data
    img = r.render(d, cal.name).astype(float)
    seg = r.render_geom_ids(d, cal.name)

    def gid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)

    robot = [i for i in range(m.ngeom) if m.geom_group[i] == 1]
    regions = {"table": [gid("table")], "block": [gid(f"{world.cfg.block.name}_visual")],
               "robot": robot, "floor": [gid("floor")], "background": [-1]}
    return {k: (np.isin(seg, ids), img) for k, ids in regions.items()}


def look(cfg) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    world, warp, gl = both(cfg)
    try:
        out = {}
        for cal in cfg.cameras:
            rw, rg = region_means(world, warp, cal), region_means(world, gl, cal)
            out[cal.name] = {}
            for k in rw:
                both_px = rw[k][0] & rg[k][0]  # pixels both call this region
                if both_px.sum() >= 20:
                    out[cal.name][k] = (rw[k][1][both_px].mean(0), rg[k][1][both_px].mean(0))
        return out
    finally:
        gl.close()
        warp.close()


def test_renderers_agree_on_the_look_and_follow_a_changed_one():
    shipped, changed = look(BASE), look(changed_look(BASE))
    for name, regions in (("shipped", shipped), ("changed", changed)):
        for cam, per in regions.items():
            assert {"table", "block", "robot"} <= set(per), (name, cam)
            for k, (w, g) in per.items():
                # mean colour of each region within 12 of 255 (measured: <= 5.4 shipped,
                # <= 9.2 changed; OpenGL lights per vertex, warp per pixel)
                assert np.abs(w - g).max() < 12, (name, cam, k, w, g)
    for cam in shipped:
        for k in ("table", "block"):
            # the changed look is a different look in both renderers, the same way
            dw = changed[cam][k][0] - shipped[cam][k][0]
            dg = changed[cam][k][1] - shipped[cam][k][1]
            assert np.abs(dg).max() > 40, (cam, k)
            assert np.abs(dw - dg).max() < 15, (cam, k, dw, dg)


# ---------------------------------------------------------------- selection and the process
def test_renderer_is_chosen_by_config_and_overrides():
    cfg = BASE.with_overrides(renderer="warp", render_device="cpu", shadows=False)
    assert (cfg.render.backend, cfg.render.device) == ("warp", "cpu")
    assert BASE.render.backend == "opengl"
    with pytest.raises(LabConfigError, match="renderer"):
        BASE.with_overrides(renderer="vulkan")
    with pytest.raises(LabConfigError, match="render device"):
        BASE.with_overrides(render_device="gpu0")
    from importlib import resources

    text = resources.files("realissim.clients.lab").joinpath("pusht_lab.yaml").read_text()
    assert "  msaa: 4\n" in text
    parsed = parse_config(text.replace("  msaa: 4\n", "  msaa: 4\n  backend: warp\n"
                                       "  supersample: 2\n"))
    assert (parsed.render.backend, parsed.render.supersample) == ("warp", 2)
    with pytest.raises(LabConfigError, match="render.backend"):
        parse_config(text.replace("  msaa: 4\n", "  msaa: 4\n  backend: optix\n"))
    with pytest.raises(LabConfigError, match="render.device"):
        parse_config(text.replace("  msaa: 4\n", "  msaa: 4\n  device: tpu\n"))
    world = LabWorld(cfg)
    before = world.model.cam_intrinsic.copy(), world.model.cam_sensorsize.copy()
    r = make_renderer(world.model, cfg.cameras, cfg.render)
    try:
        assert isinstance(r, WarpRenderer) and r.device == "cpu"
        # the sensor model went to the renderer's copy: the physics model is untouched
        assert not world.model.cam_sensorsize.any()
        np.testing.assert_array_equal(world.model.cam_intrinsic, before[0])
        np.testing.assert_array_equal(world.model.cam_sensorsize, before[1])
    finally:
        r.close()


def test_auto_renderer_falls_back_to_warp_without_opengl(monkeypatch):
    world = LabWorld(BASE)
    auto = dataclasses.replace(BASE.render, backend="auto", device="cpu")
    r = make_renderer(world.model, BASE.cameras, auto)
    try:
        assert isinstance(r, OpenGLRenderer)  # this machine has EGL (Mesa)
    finally:
        r.close()
    monkeypatch.setenv("MUJOCO_GL", "glfw")  # a windowed backend: no headless OpenGL here
    with pytest.raises(RuntimeError, match="headless"):
        make_renderer(world.model, BASE.cameras, dataclasses.replace(auto, backend="opengl"))
    r = make_renderer(world.model, BASE.cameras, auto)
    try:
        assert isinstance(r, WarpRenderer)
        assert r.render(world.data, "front").shape == (H, W, 3)
    finally:
        r.close()


def test_lab_renders_all_cameras_with_warp():
    cfg = BASE.with_overrides(renderer="warp", render_device="cpu")
    with Lab(cfg) as lab:
        lab.world.set_block_pose((0.5, 0.05), math.radians(20))
        imgs = lab.render_all()
        assert list(imgs) == lab.camera_names
        for cam, img in imgs.items():
            assert img.shape == (H, W, 3) and img.dtype == np.uint8
            # one camera alone, after a segmentation pass, is the same picture
            lab.renderer.render_geom_ids(lab._view_now(), cam)
            np.testing.assert_array_equal(lab.render(cam), img)
        r = lab.renderer
    with pytest.raises(RuntimeError, match="after close"):
        r.render(lab._view_now(), "front")
    with pytest.raises(ValueError, match="samples_per_pixel"):
        WarpRenderer(lab.world.model, cfg.cameras, device="cpu", samples_per_pixel=0)


def test_lab_process_publishes_warp_frames():
    port = free_port()
    session = open_session("router", listen=[f"tcp/127.0.0.1:{port}"])
    keys = Keys("labwarp")
    frames = Collector(session, keys.camera_rgb_all, CameraFrame.decode)
    cmd = [sys.executable, "-m", "realissim.clients.lab.main", "--connect",
           f"tcp/127.0.0.1:{port}", "--twin", keys.twin, "--width", "64", "--height", "36",
           "--renderer", "warp", "--render-device", "cpu", "--fps", "5", "--cameras", "front"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        end = time.monotonic() + 120  # a cold warp kernel cache compiles for a while
        while len(frames.snapshot()) < 3 and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.1)
        got = frames.snapshot()
        assert len(got) >= 3, "no warp frames"
        imgs = [f.image() for f in got]
        assert all(i.shape == (36, 64, 3) for i in imgs)
        img = imgs[-1].astype(int)
        red = (img[..., 0] - np.maximum(img[..., 1], img[..., 2])) > 60
        cal = SHIPPED.camera("front").resized(64, 36)
        centre = np.array([*SHIPPED.block.init_xy, 0.0]) + np.array([0.0, -0.018, 0.0125])
        u, v = project(cal.K, cal.T_world_cam, centre)
        vs, us = np.nonzero(red)
        assert len(us) >= 5 and np.hypot(us.mean() - u, vs.mean() - v) < 3.0
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        frames.sub.undeclare()
        session.close()
    assert proc.returncode == 0, out
    assert "cameras render with WarpRenderer" in out and "Traceback" not in out, out


def test_warp_device_errors_are_clear():
    import warp as wp

    world = LabWorld(BASE)
    with pytest.raises(ValueError, match="auto, cpu or cuda"):
        WarpRenderer(world.model, BASE.cameras, device="tpu")
    with pytest.raises(ValueError, match="no camera 'top'"):
        WarpRenderer(world.model, [dataclasses.replace(BASE.cameras[0], name="top")],
                     device="cpu")
    if not wp.is_cuda_available():
        with pytest.raises(RuntimeError, match="no CUDA device"):
            WarpRenderer(world.model, BASE.cameras, device="cuda")


def test_a_machine_without_libegl_still_imports_mujoco_and_renders_with_warp():
    # a GPU machine with no libEGL: MUJOCO_GL=egl would make `import mujoco` itself fail, so
    # the lab picks "disable" there; OpenGL then says why, auto renders with warp
    code = """
import ctypes.util, os
ctypes.util.find_library = lambda name: None  # as on a machine without libEGL
from realissim.clients.lab import headless_gl
print(os.environ["MUJOCO_GL"], "PYOPENGL_PLATFORM" in os.environ, headless_gl())
import dataclasses, mujoco
from realissim.clients.lab.config import load_config
from realissim.clients.lab.render import make_renderer
from realissim.clients.lab.world import LabWorld
cfg = load_config(None)
world = LabWorld(cfg)
try:
    make_renderer(world.model, cfg.cameras, dataclasses.replace(cfg.render, backend="opengl"))
except RuntimeError as e:
    print("opengl:", e)
r = make_renderer(world.model, cfg.cameras,
                  dataclasses.replace(cfg.render, backend="auto", device="cpu"))
print(type(r).__name__)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert out[0] == "disable False disable"
    assert "opengl: no OpenGL here (libEGL not found" in r.stdout and out[-1] == "WarpRenderer"
