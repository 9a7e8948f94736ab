"""Visual-force correction C(s_t, o_rgb): real frames in, one wrench per body out.

Per tick, for the bodies that take visual forces:

1. the static layer (table, robot, pusher, bodies without visual forces) is
   rendered once per camera and re-rendered (posed from the link poses on the
   device) only when the robot moved and a refinement needs it; it is the
   opaque background (colour + depth) of every later render, so occlusion by the
   arm is handled and only the corrected bodies' Gaussians are rasterized per
   iteration;
2. a persistent visual estimate of each body's pose (centre of mass and
   orientation), kept within a trust region around the twin, is refined by a few
   Adam iterations (when a camera brought a new frame) on the photometric loss
   (L1, L2 or Huber) between the render and the newest frame of every fresh
   camera, after per-camera, per-channel gain compensation (exposure changes do
   not look like motion);
3. the wrench pulls the twin toward that estimate: a PID on the pose error, with
   gains as accelerations (scaled by the body's mass and inertia), the integral
   overcoming static friction, clamped to ``max_force``/``max_torque``.

The estimate, its Adam moments and the whole refinement live on the device
(``correction_kernels.py``): per tick the host uploads the new frames' bytes, the
twin's pose and, when the robot moved, the link poses (from pinned buffers), runs
the tick (on CUDA one captured graph, replayed: static layer, refinement or hold)
and reads back one small array (estimate, losses, gains, flags) for the PID.

Offline mode never calls it. A camera whose newest frame is older than
``stale_s`` is ignored; with no fresh camera the wrench is zero.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import warp as wp

from realissim.protocol.messages import CameraFrame, CameraInfo

from . import correction_kernels as ck
from .physics.mujoco_backend import quat_rotate
from .render.gaussians import (
    GaussianDensity,
    build_scene_gaussians,
    pose_gaussians_kernel,
    quat_mul,
)
from .render.rasterizer import Rasterizer
from .scene import CameraMask, Scene
from .views import raster_intrinsics

log = logging.getLogger(__name__)


class CorrectionError(ValueError):
    """A scene the correction cannot run on (e.g. real cameras of different sizes)."""


# ---------------------------------------------------------------- kernels
@wp.kernel(enable_backward=False)
def _static_layer(rgb: wp.array(dtype=wp.vec3), alpha: wp.array(dtype=float),
                  depth: wp.array(dtype=float), user_mask: wp.array(dtype=float),
                  bg: wp.array(dtype=wp.vec3), bg_depth: wp.array(dtype=float),
                  mask: wp.array(dtype=float)):
    i = wp.tid()
    bg[i] = rgb[i]
    # pixels the scene's Gaussians do not cover (beyond the table) are not compared:
    # the twin has no model of what is there; nor are those the scene's masks leave out
    if alpha[i] > 0.5:
        bg_depth[i] = depth[i]
        mask[i] = user_mask[i]
    else:
        bg_depth[i] = wp.inf
        mask[i] = 0.0


# Per-camera sums (exposure fit, loss) are reduced by REDUCE_THREADS threads per camera,
# each looping over its share of the pixels: one atomic per thread instead of one per
# pixel, which serialized on a handful of addresses (2.8 ms per tick on an H100).
REDUCE_THREADS = 1024


@wp.kernel(enable_backward=False)
def _gain_sums(render: wp.array(dtype=wp.vec3), obs: wp.array(dtype=wp.vec3), npix: int,
               mask: wp.array(dtype=float), ro: wp.array2d(dtype=float),
               rr: wp.array2d(dtype=float)):
    c, t = wp.tid()
    s_ro = wp.vec3(0.0)
    s_rr = wp.vec3(0.0)
    i = t
    while i < npix:
        k = c * npix + i
        r = render[k] * mask[k]
        s_ro += wp.cw_mul(r, obs[k])
        s_rr += wp.cw_mul(r, r)
        i += REDUCE_THREADS
    for j in range(3):
        wp.atomic_add(ro, c, j, s_ro[j])
        wp.atomic_add(rr, c, j, s_rr[j])


@wp.kernel(enable_backward=False)
def _photometric(render: wp.array(dtype=wp.vec3), obs: wp.array(dtype=wp.vec3), npix: int,
                 mask: wp.array(dtype=float), gain: wp.array2d(dtype=float),
                 weight: wp.array(dtype=float), loss_kind: int, huber: float,
                 grad: wp.array(dtype=wp.vec3), loss: wp.array(dtype=float)):
    c, t = wp.tid()
    total = float(0.0)  # noqa: UP018 - warp needs a typed mutable local
    i = t
    while i < npix:
        k = c * npix + i
        m = mask[k]
        w = weight[c] * m / float(npix)
        r = render[k]
        o = obs[k]
        g = wp.vec3(0.0)
        for j in range(3):
            a = gain[c, j]
            e = a * r[j] - o[j]
            if loss_kind == 0:  # L1
                total += m * wp.abs(e)
                g[j] = a * wp.sign(e)
            elif loss_kind == 1:  # L2
                total += m * e * e
                g[j] = 2.0 * a * e
            else:  # Huber
                if wp.abs(e) < huber:
                    total += m * 0.5 * e * e / huber
                    g[j] = a * e / huber
                else:
                    total += m * (wp.abs(e) - 0.5 * huber)
                    g[j] = a * wp.sign(e)
        grad[k] = g * w
        i += REDUCE_THREADS
    wp.atomic_add(loss, c, total / float(npix))


@wp.kernel(enable_backward=False)
def _pose_grad(gid_body: wp.array(dtype=int), means: wp.array(dtype=wp.vec3),
               quats: wp.array(dtype=wp.vec4), g_means: wp.array(dtype=wp.vec3),
               g_quats: wp.array(dtype=wp.vec4), com: wp.array(dtype=wp.vec3),
               out: wp.array2d(dtype=float)):
    """d loss / d (translation, rotation vector) of each corrected body about its COM."""
    i = wp.tid()
    b = gid_body[i]
    gm = g_means[i]
    r = means[i] - com[b]
    gt = wp.cross(r, gm)
    q = quats[i]
    gq = g_quats[i]
    # d q / d theta_k = 0.5 * (0, e_k) (x) q, for a left perturbation exp(theta) (x) q
    gt += 0.5 * wp.vec3(
        gq[0] * (-q[1]) + gq[1] * q[0] + gq[2] * q[3] + gq[3] * (-q[2]),
        gq[0] * (-q[2]) + gq[1] * (-q[3]) + gq[2] * q[0] + gq[3] * q[1],
        gq[0] * (-q[3]) + gq[1] * q[2] + gq[2] * (-q[1]) + gq[3] * q[0])
    for k in range(3):
        wp.atomic_add(out, b, k, gm[k])
        wp.atomic_add(out, b, 3 + k, gt[k])


def camera_mask(m: CameraMask | None, width: int, height: int) -> np.ndarray:
    """(H, W) float mask of one camera: 1 where pixels are compared, 0 where left out."""
    out = np.ones((height, width), np.float32)
    if m is None:
        return out
    for u0, v0, u1, v1 in m.ignore:
        # a pixel is left out when its centre lies in the rectangle
        xs = (np.arange(width) + 0.5) / width
        ys = (np.arange(height) + 0.5) / height
        out[np.ix_((ys >= v0) & (ys < v1), (xs >= u0) & (xs < u1))] = 0.0
    if m.image is not None:
        import cv2

        img = cv2.imread(m.image, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CorrectionError(f"correction.masks: cannot read the image {m.image!r}")
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_NEAREST)
        out *= (img > 127).astype(np.float32)
    return out


# ---------------------------------------------------------------- rotations
def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation vector."""
    a = float(np.linalg.norm(v))
    if a < 1e-12:
        return np.array([1.0, *(0.5 * v)])
    return np.array([math.cos(a / 2), *(math.sin(a / 2) * v / a)])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector of a unit quaternion (w, x, y, z), angle in [0, pi]."""
    q = q if q[0] >= 0 else -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * math.atan2(s, q[0]) * q[1:] / s


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse of a unit quaternion)."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


# ---------------------------------------------------------------- the corrector
@dataclass
class _Estimate:
    """The host's copy of one body's estimate (the device holds it and the Adam moments)."""

    com: np.ndarray  # (3,) world
    quat: np.ndarray  # (4,)
    integral: np.ndarray  # PID integral of the pose error (6,)


class VisualCorrector:
    """Photometric pose tracking of the visual-force bodies and the wrench that follows."""

    LOSSES = {"l1": 0, "l2": 1, "huber": 2}

    def __init__(self, scene: Scene, model, idx, device: str = "cpu",
                 density: GaussianDensity | None = None, clock=time.time,
                 graphs: bool | None = None):
        self.scene, self.cfg, self.clock = scene, scene.correction, clock
        self.cams = [c for c in scene.cameras if c.real]
        if not self.cams:
            raise CorrectionError("scene has no real camera: nothing to correct from")
        sizes = {(c.width, c.height) for c in self.cams}
        if len(sizes) != 1:
            raise CorrectionError(f"real cameras must share one image size, got {sorted(sizes)}")
        self.W, self.H = sizes.pop()
        self.C, self.npix = len(self.cams), self.W * self.H
        self.device = wp.get_device(device)
        self.dt = 1.0 / scene.physics.rate

        g = build_scene_gaussians(scene, model, idx, density)
        self.bodies = [k for k, b in enumerate(scene.bodies) if b.visual_forces]
        body_ids = [int(idx.body_ids[k]) for k in self.bodies]
        dyn = np.isin(g.body, body_ids)
        if not dyn.any():
            raise CorrectionError("no Gaussians on the bodies that take visual forces")
        self.g = g
        self.static_idx, self.dyn_idx = np.nonzero(~dyn)[0], np.nonzero(dyn)[0]
        self.dyn_slot = np.searchsorted(body_ids, g.body[self.dyn_idx])  # slot in self.bodies
        self.mass = np.array([scene.bodies[k].mass for k in self.bodies])
        # planar bodies (resting on the table) are corrected in x, y and yaw only: the
        # contacts decide height, roll and pitch, and appearance differences between the
        # model and the real object must not press it into the table
        self.dof_mask = np.array([[1, 1, 1, 1, 1, 1] if scene.bodies[k].correction_dofs == "full"
                                  else [1, 1, 0, 0, 0, 1] for k in self.bodies], dtype=np.float64)
        self.inertia = model.body_inertia[body_ids].copy()  # principal, body frame
        self.iquat = model.body_iquat[body_ids].copy()
        self.ipos = model.body_ipos[body_ids].copy()
        d = self.device
        nb = len(self.bodies)
        nd, ns = len(self.dyn_idx), len(self.static_idx)

        def arr(a, dtype):
            return wp.array(np.ascontiguousarray(a, np.float32), dtype=dtype, device=d)

        # local Gaussian poses relative to each body's COM frame-of-origin orientation
        self.w_mean_local = arr(g.mean[self.dyn_idx] - self.ipos[self.dyn_slot], wp.vec3)
        self.w_quat_local = arr(g.quat[self.dyn_idx], wp.vec4)

        self.w_scales_s = arr(g.scale[self.static_idx] if ns else [[1e-3] * 3], wp.vec3)
        self.w_opac_s = arr(g.opacity[self.static_idx] if ns else [0.0], float)
        self.w_col_s = arr(g.color[self.static_idx] if ns else np.zeros((1, 3)), wp.vec3)
        self.w_scales_d = arr(g.scale[self.dyn_idx], wp.vec3)
        self.w_opac_d = arr(g.opacity[self.dyn_idx], float)
        self.w_col_d = arr(g.color[self.dyn_idx], wp.vec3)
        self.w_slot = wp.array(self.dyn_slot.astype(np.int32), dtype=int, device=d)
        # on CUDA the per-tick work (static layer included) is one captured graph: the
        # rasterizers must not read their overlap counts back, so they sort a fixed
        # capacity (grown, and the graphs re-captured, when a tick reports an overflow)
        self._use_graphs = self.device.is_cuda if graphs is None else graphs
        self._fixed = self._use_graphs  # stays set if a capture fails and graphs go off
        self.r_static = self._rasterizer(max(ns, 1), self.STATIC_CAPACITY_PER_RECORD
                                         * self.C * max(ns, 1))
        self.r_dyn = self._rasterizer(nd, self.DYN_CAPACITY_PER_RECORD * self.C * nd)
        # host inputs go through pinned staging buffers: one async copy each per tick
        pinned = self.device.is_cuda
        self.raw = wp.zeros(self.C * self.npix * 3, dtype=wp.uint8, device=d)  # newest frames
        self.raw_host = wp.zeros(self.C * self.npix * 3, dtype=wp.uint8, device="cpu",
                                 pinned=pinned)
        self._raw_np = self.raw_host.numpy()
        nlink = model.nbody
        self.link_pos = wp.zeros((1, nlink), dtype=wp.vec3, device=d)
        self.link_quat = wp.zeros((1, nlink), dtype=wp.quat, device=d)
        self.link_pos_host = wp.zeros((1, nlink), dtype=wp.vec3, device="cpu", pinned=pinned)
        self.link_quat_host = wp.zeros((1, nlink), dtype=wp.quat, device="cpu", pinned=pinned)
        self._link_pos_np = self.link_pos_host.numpy()
        self._link_quat_np = self.link_quat_host.numpy()
        self.w_body_s = wp.array(g.body[self.static_idx].astype(np.int32) if ns else
                                 np.zeros(1, np.int32), dtype=int, device=d)
        self.w_mean_s = arr(g.mean[self.static_idx] if ns else np.zeros((1, 3)), wp.vec3)
        self.w_quat_s = arr(g.quat[self.static_idx] if ns else [[1, 0, 0, 0]], wp.vec4)
        self.obs = wp.zeros(self.C * self.npix, dtype=wp.vec3, device=d)
        self.mask = wp.ones(self.C * self.npix, dtype=float, device=d)
        self.user_mask = arr(np.concatenate([camera_mask(self.cfg.masks.get(c.name), self.W,
                                                         self.H).ravel() for c in self.cams]),
                             float)
        self.grad_img = wp.zeros(self.C * self.npix, dtype=wp.vec3, device=d)
        self.loss = wp.zeros(self.C, dtype=float, device=d)
        self.ro = wp.zeros((self.C, 3), dtype=float, device=d)
        self.rr = wp.zeros((self.C, 3), dtype=float, device=d)
        self.gain = wp.ones((self.C, 3), dtype=float, device=d)
        self.weight = wp.zeros(self.C, dtype=float, device=d)
        self.pose_grad = wp.zeros((nb, 6), dtype=float, device=d)
        # the estimate lives on the device; the host gets a copy once per tick
        self.est_com, self.twin_com = (wp.zeros(nb, dtype=wp.vec3, device=d) for _ in "ab")
        self.est_quat, self.twin_quat = (wp.zeros(nb, dtype=wp.vec4, device=d) for _ in "ab")
        self.adam_m, self.adam_v = (wp.zeros((nb, 6), dtype=float, device=d) for _ in "ab")
        self.w_dof_mask = arr(self.dof_mask, float)
        self.w_lr = arr([self.cfg.lr_pos] * 3 + [self.cfg.lr_rot] * 3, float)
        self.flags = wp.zeros(1, dtype=int, device=d)
        self.tick_in = wp.zeros(self.C + 7 * nb + 1, dtype=float, device=d)
        self.tick_out = wp.zeros(7 * nb + 4 * self.C + 3, dtype=float, device=d)
        self._graphs: dict[str, object] = {}
        self.means_d = wp.zeros(nd, dtype=wp.vec3, device=d)
        self.quats_d = wp.zeros(nd, dtype=wp.vec4, device=d)
        self.means_s = wp.zeros(max(ns, 1), dtype=wp.vec3, device=d)
        self.quats_s = wp.zeros(max(ns, 1), dtype=wp.vec4, device=d)
        self.static_ok = wp.zeros(1, dtype=int, device=d)  # has the static layer been drawn
        self.Ts = np.stack([c.T for c in self.cams])
        self.Ks = np.stack([c.K for c in self.cams])
        self._apply_cameras()
        self.frame_seq: dict[str, tuple[int, float]] = {}
        self.sim_clock = False  # lockstep: judge frame age by sim time (set by the server)
        self.sim_now = 0.0
        self.est: list[_Estimate] | None = None
        self._static_q: np.ndarray | None = None
        self._new_frames = False
        self.last_info: dict[str, dict] = {}

    # ------------------------------------------------------------ inputs
    def _apply_cameras(self) -> None:
        views, Ks = np.linalg.inv(self.Ts), raster_intrinsics(self.Ks)
        self.r_static.set_cameras(views, Ks)
        self.r_dyn.set_cameras(views, Ks)

    def set_calibration(self, name: str, info: CameraInfo) -> str | None:
        """Use calibration from ``camera/<name>/info``; returns a reason if it is refused."""
        names = [c.name for c in self.cams]
        if name not in names:
            return f"camera/info: {name!r} is not a real camera of this scene"
        if (info.width, info.height) != (self.W, self.H):
            return (f"camera/info: {name!r} is {info.width}x{info.height}, the scene's real "
                    f"cameras are {self.W}x{self.H}")
        k = names.index(name)
        if np.allclose(self.Ts[k], info.T_world_cam) and np.allclose(self.Ks[k], info.K):
            return None
        self.Ts[k], self.Ks[k] = info.T_world_cam, info.K
        self._apply_cameras()
        self._static_q = None  # the static layer must be re-rendered for the new view
        return None

    def _ingest(self, frames: dict[str, CameraFrame], now: float) -> np.ndarray:
        """Upload new frames (their bytes); return per-camera weights (1 fresh, 0 stale or
        missing)."""
        w = np.zeros(self.C, np.float32)
        n3 = self.npix * 3
        for k, cam in enumerate(self.cams):
            f = frames.get(cam.name)
            if f is None:
                continue
            # in lockstep the world runs on sim time: a frame's age is sim time behind
            age = (self.sim_now - f.sim_time) if self.sim_clock else (now - f.stamp)
            cinfo = self.last_info.setdefault(cam.name, {})
            cinfo["age_ms"] = age * 1e3
            if age > self.cfg.stale_s:
                continue
            if self.frame_seq.get(cam.name) != (f.seq, f.stamp):
                img = f.image()
                if img.shape != (self.H, self.W, 3):
                    continue  # the server rejects such frames with an event before this
                # the bytes go up as they came (a quarter of float32's); a kernel converts
                self._raw_np[k * n3:(k + 1) * n3] = img.reshape(-1)
                self.frame_seq[cam.name] = (f.seq, f.stamp)
                self._new_frames = True
            w[k] = 1.0
        if self._new_frames:
            wp.copy(self.raw, self.raw_host)
        return w

    # ------------------------------------------------------------ rendering
    def _stage_links(self, link_pos: np.ndarray, link_quat: np.ndarray) -> None:
        """Upload the link poses the static layer is posed from (async, from pinned memory)."""
        self._link_pos_np[0] = link_pos
        self._link_quat_np[0] = link_quat
        wp.copy(self.link_pos, self.link_pos_host)
        wp.copy(self.link_quat, self.link_quat_host)

    def _static_ops(self) -> None:
        """Pose the static Gaussians from the link poses, render them, make the layer."""
        if len(self.static_idx) == 0:
            return
        d = self.device
        wp.launch(pose_gaussians_kernel, dim=(1, len(self.static_idx)), device=d,
                  inputs=[self.w_body_s, self.w_mean_s, self.w_quat_s, self.link_pos,
                          self.link_quat], outputs=[self.means_s, self.quats_s])
        rgb, alpha, depth = self.r_static.forward(self.means_s, self.quats_s, self.w_scales_s,
                                                  self.w_opac_s, self.w_col_s)
        wp.launch(_static_layer, dim=self.C * self.npix, device=d,
                  inputs=[rgb.flatten(), alpha.flatten(), depth.flatten(), self.user_mask],
                  outputs=[self.r_dyn.bg, self.r_dyn.bg_depth, self.mask])

    # initial Gaussian-tile overlaps per (camera, Gaussian) of the fixed-capacity sorts
    DYN_CAPACITY_PER_RECORD = 16
    STATIC_CAPACITY_PER_RECORD = 8

    def _rasterizer(self, n: int, capacity: int) -> Rasterizer:
        """A rasterizer of ``n`` Gaussians (fixed capacity when graphs are used)."""
        return Rasterizer(n, self.C, self.W, self.H, device=self.device,
                          capacity=max(capacity, 1 << 16) if self._fixed else None,
                          capturable=self._fixed)

    def _grow(self, which: str) -> None:
        """Replace a rasterizer by one with room for the last tick's overlaps."""
        old = getattr(self, which)
        need = old.num_intersections()
        log.warning("correction: %d Gaussian-tile overlaps exceeded the capacity %d; "
                    "growing it and re-capturing", need, old.capacity)
        new = self._rasterizer(old.G, 2 * max(need, old.capacity))
        new.set_cameras(old.viewmats, old.Ks)
        wp.copy(new.bg, old.bg)
        wp.copy(new.bg_depth, old.bg_depth)
        setattr(self, which, new)
        self._graphs.clear()  # they hold the old buffers

    # ------------------------------------------------------------ device passes
    def _begin_ops(self) -> None:
        wp.launch(ck.begin_tick, dim=1, device=self.device,
                  inputs=[self.tick_in, self.C, len(self.bodies), self.weight, self.twin_com,
                          self.twin_quat, self.est_com, self.est_quat, self.adam_m,
                          self.adam_v, self.w_dof_mask, self.TRUST_M, self.TRUST_RAD,
                          self.flags])

    def _pack_ops(self) -> None:
        wp.launch(ck.pack_tick, dim=1, device=self.device,
                  inputs=[self.est_com, self.est_quat, self.loss, self.gain, self.flags,
                          self.r_dyn.overflow, self.r_static.overflow, len(self.bodies),
                          self.C],
                  outputs=[self.tick_out])

    def _hold_ops(self) -> None:
        """A tick without a new frame: the estimate only follows the trust region."""
        self._begin_ops()
        self._pack_ops()

    def _refine_static_ops(self) -> None:
        """A refinement after the robot moved: the static layer is redrawn first."""
        self._static_ops()
        self._refine_ops()

    def _refine_ops(self) -> None:
        """A tick with a new frame: ``iterations`` Adam steps on the photometric loss.

        Only launches on preallocated buffers, no host reads: capturable as one graph."""
        d, n, cfg = self.device, self.C * self.npix, self.cfg
        self._begin_ops()
        wp.launch(ck.frames_to_float, dim=n, device=d,
                  inputs=[self.raw, float(np.float32(1.0 / 255.0))], outputs=[self.obs])
        kind = self.LOSSES[cfg.loss]
        b1, b2 = 0.6, 0.9
        for it in range(cfg.iterations):
            wp.launch(ck.pose_gaussians, dim=len(self.dyn_idx), device=d,
                      inputs=[self.w_slot, self.w_mean_local, self.w_quat_local, self.est_com,
                              self.est_quat], outputs=[self.means_d, self.quats_d])
            rgb, _, _ = self.r_dyn.forward(self.means_d, self.quats_d, self.w_scales_d,
                                           self.w_opac_d, self.w_col_d)
            flat = rgb.flatten()
            if it == 0:  # exposure compensation from the first render of the tick
                self.ro.zero_()
                self.rr.zero_()
                wp.launch(_gain_sums, dim=(self.C, REDUCE_THREADS), device=d,
                          inputs=[flat, self.obs, self.npix, self.mask],
                          outputs=[self.ro, self.rr])
                wp.launch(ck.exposure_gain, dim=(self.C, 3), device=d,
                          inputs=[self.ro, self.rr], outputs=[self.gain])
            self.loss.zero_()
            wp.launch(_photometric, dim=(self.C, REDUCE_THREADS), device=d,
                      inputs=[flat, self.obs, self.npix, self.mask, self.gain, self.weight,
                              kind, 0.05],
                      outputs=[self.grad_img, self.loss])
            self.r_dyn.backward(self.grad_img)
            self.pose_grad.zero_()
            wp.launch(_pose_grad, dim=len(self.dyn_idx), device=d,
                      inputs=[self.w_slot, self.means_d, self.quats_d, self.r_dyn.grad_means,
                              self.r_dyn.grad_quats, self.est_com], outputs=[self.pose_grad])
            t = it + 1  # Adam's bias correction restarts every tick, its moments do not
            wp.launch(ck.adam_step, dim=len(self.bodies), device=d,
                      inputs=[self.pose_grad, self.w_dof_mask, self.w_lr, b1, b2,
                              1.0 - b1**t, 1.0 - b2**t, self.adam_m, self.adam_v,
                              self.est_com, self.est_quat, self.twin_com, self.twin_quat,
                              self.TRUST_M, self.TRUST_RAD, self.flags])
        self._pack_ops()

    def _replay(self, name: str, ops: Callable[[], None]) -> None:
        """Run ``ops`` as a captured CUDA graph (captured on first use), else as launches."""
        if not self._use_graphs:
            ops()
            return
        graph = self._graphs.get(name)
        if graph is None:
            try:
                with wp.ScopedCapture(device=self.device) as cap:
                    ops()
                graph = self._graphs[name] = cap.graph
            except Exception as exc:  # noqa: BLE001 - any capture failure: run uncaptured
                log.warning("correction: CUDA graph capture failed (%s); using plain "
                            "launches", exc)
                self._use_graphs = False
                self._graphs.clear()
                ops()
                return
        wp.capture_launch(graph)

    def _run_tick(self, weights: np.ndarray, com: np.ndarray, quat: np.ndarray, init: bool,
                  refine: bool, static: bool = False) -> np.ndarray:
        """Upload the tick's inputs, run it on the device, read its outputs (one copy each).

        ``static``: redraw the static layer first (the link poses are staged)."""
        x = np.concatenate([weights, com.ravel(), quat.ravel(), [1.0 if init else 0.0]])
        self.tick_in.assign(x.astype(np.float32))
        if refine and static:
            self._replay("refine_static", self._refine_static_ops)
        elif refine:
            self._replay("refine", self._refine_ops)
        else:
            self._replay("hold", self._hold_ops)
        return self.tick_out.numpy().astype(np.float64)

    # ------------------------------------------------------------ the step
    def _twin_pose(self, st) -> tuple[np.ndarray, np.ndarray]:
        pos = st.body_pos[0, self.bodies]
        quat = st.body_quat[0, self.bodies]
        return pos + quat_rotate(quat, self.ipos), quat

    def reset(self) -> None:
        """Forget the visual estimates (after a teleport of the twin)."""
        self.est = None

    def correct(self, twin, frames: dict[str, CameraFrame]) -> tuple[np.ndarray, dict]:
        """One correction: (wrench (B, 6) world frame at each COM, per-camera info)."""
        cfg = self.cfg
        nb = len(self.scene.bodies)
        wrench = np.zeros((nb, 6))
        self.sim_now = twin.sim_time()
        self._new_frames = False
        weights = self._ingest(frames, self.clock())
        info = {c.name: {"used": bool(weights[k]), "age_ms": self.last_info.get(
            c.name, {}).get("age_ms", -1.0)} for k, c in enumerate(self.cams)}
        st = twin.physics.state()
        com, quat = self._twin_pose(st)
        vel = st.body_linvel[0, self.bodies]
        omega = st.body_angvel[0, self.bodies]
        init = self.est is None  # the device estimate restarts from the twin
        if init:
            self.est = [_Estimate(c.copy(), q.copy(), np.zeros(6)) for c, q in zip(com, quat)]
        if not weights.any() or cfg.iterations == 0:
            self.est = None  # nothing to track: start again from the twin when frames return
            self.last_info = info
            return wrench, info
        # the static layer is redrawn, inside the tick's graph, when the robot has moved
        # since it was last drawn (it is only needed by refinements)
        refine = self._new_frames
        static = refine and (self._static_q is None
                             or np.abs(st.q[0] - self._static_q).max() > 2e-3)
        if static:
            lpos, lquat = twin.physics.link_poses()
            self._stage_links(lpos[0], lquat[0])
            self._static_q = st.q[0].copy()
        # The estimate is not predicted with the twin's velocity: a twin moved by its
        # own correction would then carry the estimate along (positive feedback). It is
        # kept within a trust region around the twin instead. It is refined only when a
        # camera brought a new frame (cameras run at 30 Hz, the twin at 60+): in between
        # it is held and the wrench still acts.
        out = self._run_tick(weights, com, quat, init, refine, static)
        nc, C = len(self.bodies), self.C
        est_com = out[:3 * nc].reshape(nc, 3)
        est_quat = out[3 * nc:7 * nc].reshape(nc, 4)
        o = 7 * nc
        gains = out[o + C:o + 4 * C].reshape(C, 3)
        if refine and out[o + 4 * C + 1] > 0:
            self._grow("r_dyn")  # this tick lost some overlaps; the next one will not
        if static and out[o + 4 * C + 2] > 0:
            self._grow("r_static")
            self._static_q = None  # drawn with missing overlaps: draw it again
        if out[o + 4 * C] > 0 or not (np.isfinite(est_com).all() and np.isfinite(est_quat).all()):
            self.est = None
            info["_warning"] = {"reason": "non-finite correction gradient; estimate reset"}
            return wrench, info
        losses = (out[o:o + C] if refine else
                  np.array([self.last_info.get(c.name, {}).get("error", 0.0) for c in self.cams]))
        for k, cam in enumerate(self.cams):
            info[cam.name].update(error=float(losses[k]), gain=[float(x) for x in gains[k]])
        for k, e in enumerate(self.est):
            e.com, e.quat = est_com[k], est_quat[k]
            wrench[self.bodies[k]] = self._wrench(k, e, com[k], quat[k], vel[k], omega[k])
        self.last_info = info
        return wrench, info

    TRUST_M, TRUST_RAD = 0.04, float(np.deg2rad(25.0))

    def _wrench(self, k: int, e: _Estimate, com: np.ndarray, quat: np.ndarray,
                vel: np.ndarray, omega: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        dp = e.com - com
        dth = quat_to_rotvec(quat_mul(e.quat, quat_conj(quat)))
        err = np.concatenate([dp, dth]) * self.dof_mask[k]
        dp, dth = err[:3], err[3:]
        # inside the deadband the integral bleeds off, so a converged body is not left
        # preloaded against static friction (it would jump when touched)
        settled = np.concatenate([np.full(3, np.linalg.norm(dp) < 1e-3),
                                  np.full(3, np.linalg.norm(dth) < np.deg2rad(0.5))])
        e.integral = np.where(settled, 0.9 * e.integral, e.integral + err * self.dt)
        e.integral = np.clip(e.integral, -cfg.integral_limit, cfg.integral_limit)
        mask = self.dof_mask[k]
        acc = (cfg.kp_force * dp + cfg.ki_force * e.integral[:3] - cfg.kd_force * vel) * mask[:3]
        alpha = (cfg.kp_torque * dth + cfg.ki_torque * e.integral[3:]
                 - cfg.kd_torque * omega) * mask[3:]
        force = self.mass[k] * acc
        # world inertia: R diag(I) R^T, R the principal axes in the world
        R = _quat_matrix(quat_mul(quat, self.iquat[k]))
        torque = R @ (self.inertia[k] * (R.T @ alpha))
        f_n, t_n = np.linalg.norm(force), np.linalg.norm(torque)
        if f_n > cfg.max_force:
            force *= cfg.max_force / f_n
        if t_n > cfg.max_torque:
            torque *= cfg.max_torque / t_n
        return np.concatenate([force, torque])


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
