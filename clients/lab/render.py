"""The lab's camera renderers behind one interface, and the OpenGL (EGL) one.

Two backends draw the same calibrated cameras of the same model: MuJoCo's OpenGL
renderer here (headless EGL or OSMesa) and mujoco-warp's ray tracer
(``render_warp``, CPU or CUDA, no OpenGL). ``make_renderer`` picks one from the
config; callers see only ``render``, ``render_all``, ``render_geom_ids`` and ``close``.

OpenGL: the frustum of every camera is set from its OpenCV ``K`` (see
``optics.gl_frustum``), so a world point lands on the pixel the pinhole model
predicts. An OpenGL context belongs to one thread: create, use and close a
renderer in the same one.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import Protocol

import mujoco
import numpy as np

from .config import RENDERERS, CameraCal, RenderCfg
from .optics import gl_frustum

log = logging.getLogger("realissim.lab")


class Renderer(Protocol):
    """What the lab needs from a renderer of its calibrated cameras."""

    cameras: dict[str, CameraCal]

    def render(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """RGB (H, W, 3) uint8 of camera ``name``."""

    def render_all(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """RGB of every camera, same instant."""

    def render_geom_ids(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """Geom id per pixel (H, W) int32, -1 for background."""

    def close(self) -> None:
        """Free the renderer's resources."""


def make_renderer(model: mujoco.MjModel, cameras: Sequence[CameraCal], render: RenderCfg
                  ) -> Renderer:
    """The renderer ``render.backend`` names (``opengl``, ``warp`` or ``auto``) for these cameras.

    ``auto`` is OpenGL where a headless context starts, warp where none does (the GPU
    machine has no OpenGL); the fallback is logged.
    """
    if render.backend == "opengl":
        return OpenGLRenderer(model, cameras)
    if render.backend == "auto":
        try:
            return OpenGLRenderer(model, cameras)
        except Exception as e:  # no libEGL, no display device, no PyOpenGL: all mean "none"
            log.warning("OpenGL renderer unavailable (%s): rendering with warp", e)
    if render.backend in ("warp", "auto"):
        from .render_warp import WarpRenderer  # imports warp only when asked for

        return WarpRenderer(model, cameras, device=render.device,
                            samples_per_pixel=render.supersample)
    raise ValueError(f"render.backend: {render.backend!r} is not one of {RENDERERS}")


def _gl_context_class():
    # MUJOCO_GL picks the backend; anything with a window cannot run headless
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "egl":
        from mujoco.egl import GLContext
    elif backend in ("disable", "disabled", "off", "false", "0"):
        raise RuntimeError("no OpenGL here (libEGL not found, MUJOCO_GL=disable): install "
                           "libegl1 or render with --renderer warp")
    else:
        raise RuntimeError(f"the lab renders headless: set MUJOCO_GL=egl (or osmesa) before "
                           f"importing mujoco, not {backend!r}")
    return GLContext


class OpenGLRenderer:
    """Offscreen OpenGL renderer of named cameras of a lab model; ``render(data, name)`` -> RGB."""

    def __init__(self, model: mujoco.MjModel, cameras: Sequence[CameraCal], max_geom: int = 2000):
        if not cameras:
            raise ValueError("OpenGLRenderer: no cameras to render")
        self.model = model
        self.cameras = {c.name: c for c in cameras}
        self._ids = {}
        for c in cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c.name)
            if cid < 0:
                raise ValueError(f"OpenGLRenderer: the model has no camera {c.name!r}")
            if c.width > model.vis.global_.offwidth or c.height > model.vis.global_.offheight:
                raise ValueError(f"OpenGLRenderer: camera {c.name!r} is {c.width}x{c.height}, "
                                 "larger than the model's offscreen buffer")
            self._ids[c.name] = cid
        w = max(c.width for c in cameras)
        h = max(c.height for c in cameras)
        self._ctx = _gl_context_class()(w, h)
        self._ctx.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scn = mujoco.MjvScene(model, maxgeom=max_geom)
        self._opt = mujoco.MjvOption()  # default groups 0-2 visible: collision boxes (3) hidden
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._buf = {c.name: np.empty((c.height, c.width, 3), np.uint8) for c in cameras}

    def _draw(self, data: mujoco.MjData, name: str, segmentation: bool) -> np.ndarray:
        if self._con is None:
            raise RuntimeError("OpenGLRenderer: render called after close")
        cal = self.cameras.get(name)
        if cal is None:
            raise KeyError(f"OpenGLRenderer: unknown camera {name!r} (have {list(self.cameras)})")
        self._ctx.make_current()
        self._cam.fixedcamid = self._ids[name]
        mujoco.mjv_updateScene(self.model, data, self._opt, self._pert, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scn)
        for gl in self._scn.camera:  # both eyes of the (unused) stereo pair
            c, hw, bottom, top = gl_frustum(cal.K, cal.width, cal.height, gl.frustum_near)
            gl.frustum_center, gl.frustum_width = c, hw
            gl.frustum_bottom, gl.frustum_top = bottom, top
        self._scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        self._scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        rect = mujoco.MjrRect(0, 0, cal.width, cal.height)
        mujoco.mjr_render(rect, self._scn, self._con)
        buf = self._buf[name]
        mujoco.mjr_readPixels(buf, None, rect, self._con)
        return buf[::-1]  # OpenGL rows run bottom-up

    def render(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """RGB image (H, W, 3) uint8 of camera ``name`` showing ``data``'s current poses."""
        return np.ascontiguousarray(self._draw(data, name, False))

    def render_all(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One RGB image per camera, all of ``data``'s instant."""
        return {n: self.render(data, n) for n in self.cameras}

    def render_geom_ids(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """Per-pixel model geom id (H, W) int32 of camera ``name``, -1 where nothing is hit."""
        img = self._draw(data, name, True).astype(np.int64)
        seg = img[..., 0] + img[..., 1] * 256 + img[..., 2] * 65536 - 1
        n = self._scn.ngeom
        objid = np.array([self._scn.geoms[i].objid for i in range(n)], np.int64)
        objtype = np.array([self._scn.geoms[i].objtype for i in range(n)], np.int64)
        is_geom = objtype == int(mujoco.mjtObj.mjOBJ_GEOM)
        lut = np.where(is_geom, objid, -1)
        out = np.full(seg.shape, -1, np.int32)
        ok = (seg >= 0) & (seg < n)
        out[ok] = lut[seg[ok]]
        return out

    def close(self) -> None:
        """Free the GL context and MuJoCo's render context (call in the rendering thread)."""
        if self._con is not None:
            self._ctx.make_current()
            self._con.free()
            self._con = None
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None

    def __enter__(self) -> OpenGLRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


LabRenderer = OpenGLRenderer  # the name it had before there was a second backend
