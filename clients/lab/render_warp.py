"""Ray-traced rendering of the lab's real cameras with mujoco-warp, no OpenGL needed.

Poses come from the caller's MuJoCo ``MjData`` (after ``mj_kinematics`` and
``mj_camlight``, as for the OpenGL path); only the geom, camera and light frames
are copied to the device, then the scene BVH is refit and every requested camera
is traced in one launch. Calibration: each camera's OpenCV ``K`` becomes MuJoCo's
sensor model (sensor size = image size in pixels, focal length and principal-point
offset in pixels) on a private copy of the model, so rays pass through the pixel
centres the pinhole model predicts. Runs on warp's CPU device or on CUDA.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import mujoco
import numpy as np

from .config import CameraCal


def sensor_intrinsics(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo ``cam_sensorsize`` and ``cam_intrinsic`` (fx, fy, cx, cy) reproducing OpenCV ``K``.

    mujoco-warp spans the image over ``[-(W/2 - cx), W/2 + cx] / fx`` at unit depth
    with samples at pixel centres, so with the sensor in pixels the offset is the
    principal point's distance from the image centre, OpenCV's being at pixel
    centres (``W/2 - 0.5`` is the middle): ``cx = W/2 - 0.5 - K[0, 2]`` (rows: y up).
    """
    if abs(K[0, 1]) > 1e-9:
        raise ValueError("sensor_intrinsics: skewed intrinsics (K[0,1] != 0) cannot be rendered")
    size = np.array([float(width), float(height)])
    intr = np.array([K[0, 0], K[1, 1], width / 2 - 0.5 - K[0, 2], height / 2 - 0.5 - K[1, 2]])
    return size, intr


def _warp_device(device: str) -> str:
    import warp as wp

    wp.init()
    if device in ("", "auto"):
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    if device.startswith("cuda") and not wp.is_cuda_available():
        raise RuntimeError(f"WarpRenderer: device {device!r} asked for, but warp sees no CUDA "
                           "device")
    if device != "cpu" and not device.startswith("cuda"):
        raise ValueError(f"WarpRenderer: device must be auto, cpu or cuda[:N], not {device!r}")
    return device


class WarpRenderer:
    """mujoco-warp renderer of named cameras of a lab model; ``render(data, name)`` -> RGB."""

    def __init__(self, model: mujoco.MjModel, cameras: Sequence[CameraCal], device: str = "auto",
                 samples_per_pixel: int = 1, shadow_light_fraction: float = 0.0):
        if not cameras:
            raise ValueError("WarpRenderer: no cameras to render")
        if samples_per_pixel < 1:
            raise ValueError(f"WarpRenderer: samples_per_pixel must be >= 1, got "
                             f"{samples_per_pixel}")
        import mujoco_warp as mjw
        import warp as wp

        self._wp, self._mjw = wp, mjw
        self.device = _warp_device(device)
        self.cameras = {c.name: c for c in cameras}
        # the sensor model is written on a private copy: the lab's physics model stays as it is
        mjm = copy.copy(model)
        self._slot = {}
        for i, c in enumerate(cameras):
            cid = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_CAMERA, c.name)
            if cid < 0:
                raise ValueError(f"WarpRenderer: the model has no camera {c.name!r}")
            size, intr = sensor_intrinsics(np.asarray(c.K, np.float64), c.width, c.height)
            mjm.cam_sensorsize[cid] = size
            mjm.cam_intrinsic[cid] = intr
            mjm.cam_resolution[cid] = (c.width, c.height)
            self._slot[c.name] = i
        self._order = [c.name for c in cameras]
        with wp.ScopedDevice(self.device):
            self._m = mjw.put_model(mjm)
            self._d = mjw.put_data(mjm, mujoco.MjData(mjm))
            # one context for all cameras, all outputs allocated; the per-camera flags
            # pick what a call traces (the kernel skips cameras with every flag off)
            self._rc = mjw.create_render_context(
                mjm, nworld=1, cam_res=[(c.width, c.height) for c in cameras],
                render_rgb=True, render_depth=False, render_seg=True,
                cam_active=self._order, use_textures=True,
                use_shadows=bool(np.any(mjm.light_castshadow)), render_skybox=True,
                samples_per_pixel=samples_per_pixel,
                shadow_light_fraction=shadow_light_fraction)
        rc = self._rc
        self._rgb_adr = rc.rgb_adr.numpy()
        self._seg_adr = rc.seg_adr.numpy()
        self._flags: tuple | None = None
        self._n = len(cameras)
        self._closed = False

    def _upload(self, data: mujoco.MjData) -> None:
        wp, d = self._wp, self._d
        # (1, n, ...) views of the host arrays: one copy each, no per-element work
        for name, shape in (("geom_xpos", (3,)), ("geom_xmat", (3, 3)), ("cam_xpos", (3,)),
                            ("cam_xmat", (3, 3)), ("light_xpos", (3,)), ("light_xdir", (3,))):
            src = getattr(data, name)
            if src.size == 0:
                continue
            dst = getattr(d, name)
            host = np.ascontiguousarray(src, np.float32).reshape(1, -1, *shape)
            wp.copy(dst, wp.array(host, dtype=dst.dtype, device="cpu"))

    def _set_flags(self, rgb: Sequence[bool], seg: Sequence[bool]) -> None:
        flags = (tuple(rgb), tuple(seg))
        if flags != self._flags:
            self._rc.render_rgb.assign(np.array(rgb, bool))
            self._rc.render_seg.assign(np.array(seg, bool))
            self._flags = flags

    def _trace(self, data: mujoco.MjData, names: Sequence[str], seg: bool) -> None:
        if self._closed:
            raise RuntimeError("WarpRenderer: render called after close")
        for n in names:
            if n not in self._slot:
                raise KeyError(f"WarpRenderer: unknown camera {n!r} (have {self._order})")
        on = [c in names for c in self._order]
        off = [False] * self._n
        with self._wp.ScopedDevice(self.device):
            self._set_flags(off if seg else on, on if seg else off)
            self._upload(data)
            self._mjw.refit_bvh(self._m, self._d, self._rc)
            self._mjw.render(self._m, self._d, self._rc)

    def _rgb(self, packed: np.ndarray, name: str) -> np.ndarray:
        c = self.cameras[name]
        a = int(self._rgb_adr[self._slot[name]])
        px = packed[a:a + c.width * c.height].reshape(c.height, c.width)
        # 0xAARRGGBB little-endian: bytes are B, G, R, A
        return np.ascontiguousarray(px.view(np.uint8).reshape(c.height, c.width, 4)[..., 2::-1])

    def render(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """RGB image (H, W, 3) uint8 of camera ``name`` showing ``data``'s current poses."""
        self._trace(data, [name], False)
        return self._rgb(self._rc.rgb_data.numpy()[0], name)

    def render_all(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One RGB image per camera, traced in one launch."""
        self._trace(data, self._order, False)
        packed = self._rc.rgb_data.numpy()[0]
        return {n: self._rgb(packed, n) for n in self._order}

    def render_geom_ids(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """Per-pixel model geom id (H, W) int32 of camera ``name``, -1 where nothing is hit."""
        self._trace(data, [name], True)
        c = self.cameras[name]
        a = int(self._seg_adr[self._slot[name]])
        seg = self._rc.seg_data.numpy()[0, a:a + c.width * c.height].reshape(c.height, c.width, 2)
        ids = seg[..., 0].astype(np.int32)
        ids[seg[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
        return ids

    def close(self) -> None:
        """Drop the device buffers (any thread)."""
        self._closed = True
        self._rc = self._m = self._d = None

    def __enter__(self) -> WarpRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
