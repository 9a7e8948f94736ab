"""The correction's device side: a visual estimate of each corrected body's pose.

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
3. optionally (``correction.appearance_rate`` > 0), the static layer's colours follow
   the frames slowly where no corrected body is drawn and the difference is small
   (lighting drift), as a per-pixel residual reset wherever the static render changes.

The estimate, its Adam moments and the whole refinement live on the device
(``kernels.py``): per tick the host uploads the new frames' bytes, the twin's pose
and, when the robot moved, the link poses (from pinned buffers), runs the tick (on
CUDA one captured graph, replayed: static layer, refinement or hold) and reads back
one small array, laid out by :class:`OutputLayout`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..physics.mujoco_backend import quat_rotate
from ..render.gaussians import GaussianDensity, build_scene_gaussians, pose_gaussians_kernel
from ..render.rasterizer import Rasterizer
from ..render.scratch import ZeroGroup
from ..scene import Scene
from ..views import raster_intrinsics
from . import kernels as ck
from .interface import CorrectionError
from .masks import camera_mask

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- tick layouts
@dataclass(frozen=True)
class InputLayout:
    """The tick's one host->device array: [weights C | twin COM 3nb | twin quat 4nb | init]."""

    nb: int
    C: int

    @property
    def com(self) -> int:
        return self.C

    @property
    def quat(self) -> int:
        return self.C + 3 * self.nb

    @property
    def init(self) -> int:
        return self.C + 7 * self.nb

    @property
    def size(self) -> int:
        return self.init + 1

    def pack(self, weights: np.ndarray, com: np.ndarray, quat: np.ndarray,
             init: bool) -> np.ndarray:
        """The float32 array of one tick's inputs."""
        return np.concatenate([weights, com.ravel(), quat.ravel(),
                               [1.0 if init else 0.0]]).astype(np.float32)


@dataclass
class EstimatorOutput:
    """What one device tick reports back (float64 copies)."""

    est_com: np.ndarray  # (nb, 3) estimated COM of each corrected body, world
    est_quat: np.ndarray  # (nb, 4)
    losses: np.ndarray  # (C,) photometric loss of each camera (last refinement iteration)
    gains: np.ndarray  # (C, 3) exposure gain per camera and channel
    nonfinite: bool  # a gradient was NaN/inf: the estimate was left alone
    overflow_dyn: bool  # the corrected bodies' rasterizer lost Gaussian-tile overlaps
    overflow_static: bool  # the static layer's rasterizer did
    refined: bool = False  # the tick refined on new frames (else it held the estimate)


@dataclass(frozen=True)
class OutputLayout:
    """The tick's one device->host array: [est COM 3nb | est quat 4nb | loss C | gain 3C |
    non-finite flag | dynamic overflow | static overflow]."""

    nb: int
    C: int

    @property
    def com(self) -> int:
        return 0

    @property
    def quat(self) -> int:
        return 3 * self.nb

    @property
    def loss(self) -> int:
        return 7 * self.nb

    @property
    def gain(self) -> int:
        return self.loss + self.C

    @property
    def flags(self) -> int:
        return self.gain + 3 * self.C

    @property
    def size(self) -> int:
        return self.flags + 3

    def read(self, flat: np.ndarray) -> EstimatorOutput:
        """Name the parts of one read-back array."""
        nb, C = self.nb, self.C
        return EstimatorOutput(
            est_com=flat[self.com:self.quat].reshape(nb, 3),
            est_quat=flat[self.quat:self.loss].reshape(nb, 4),
            losses=flat[self.loss:self.gain].copy(),
            gains=flat[self.gain:self.flags].reshape(C, 3),
            nonfinite=bool(flat[self.flags] > 0), overflow_dyn=bool(flat[self.flags + 1] > 0),
            overflow_static=bool(flat[self.flags + 2] > 0))


# ---------------------------------------------------------------- refinement path
PATH_ENV = "REALISSIM_CORRECTION_PATH"  # the default path's spec, for the daemon and benches


@dataclass(frozen=True)
class TickPath:
    """Which of the refinement's launch-saving changes are on (all by default; none is the
    reference path they are tested and timed against). Results are the same either way,
    up to the order of float sums.

    ``cull_tiles``: the corrected bodies' backward runs only the tiles they touch;
    ``fused_loss``: the photometric loss is computed in that backward (no loss kernel, no
    gradient image); ``batch_zero``: the per-refinement buffers clear with a few memsets
    instead of ~50."""

    cull_tiles: bool = True
    fused_loss: bool = True
    batch_zero: bool = True

    FEATURES = {"cull": "cull_tiles", "fuse": "fused_loss", "zero": "batch_zero"}

    @classmethod
    def parse(cls, spec: str) -> TickPath:
        """``"new"`` (everything), ``"old"`` (nothing) or features joined by ``+``:
        ``"cull"``, ``"fuse"``, ``"zero"`` (e.g. ``"cull+zero"``)."""
        spec = spec.strip().lower()
        if spec in ("new", "all", ""):
            return cls()
        if spec in ("old", "none", "reference"):
            return cls(False, False, False)
        names = spec.split("+")
        bad = [n for n in names if n not in cls.FEATURES]
        if bad:
            raise CorrectionError(f"correction path {spec!r}: unknown {bad}; use new, old or "
                                  f"features of {sorted(cls.FEATURES)} joined by '+'")
        return cls(**{f: k in names for k, f in cls.FEATURES.items()})

    @classmethod
    def resolve(cls, path: TickPath | str | None) -> TickPath:
        """A path, its spec, or None: the spec in ``$REALISSIM_CORRECTION_PATH``, else new."""
        if isinstance(path, TickPath):
            return path
        return cls.parse(os.environ.get(PATH_ENV, "new") if path is None else path)

    @property
    def name(self) -> str:
        """The spec that parses back to this path."""
        on = [k for k, f in self.FEATURES.items() if getattr(self, f)]
        return "new" if len(on) == 3 else "old" if not on else "+".join(on)


# ---------------------------------------------------------------- the estimator
class PoseEstimator:
    """Device buffers, static layer, rasterizers, graph capture and growth, the refinement."""

    LOSSES = {"l1": 0, "l2": 1, "huber": 2}
    HUBER = 0.05  # the Huber loss's threshold (colour units)
    TRUST_M, TRUST_RAD = 0.04, float(np.deg2rad(25.0))
    # initial Gaussian-tile overlaps per (camera, Gaussian) of the fixed-capacity sorts
    DYN_CAPACITY_PER_RECORD = 16
    STATIC_CAPACITY_PER_RECORD = 8
    # the robot must move this far (rad, any joint) before the static layer is redrawn
    STATIC_REDRAW_RAD = 2e-3

    def __init__(self, scene: Scene, model, idx, device: str = "cpu",
                 density: GaussianDensity | None = None, graphs: bool | None = None,
                 path: TickPath | str | None = None):
        self.cfg = scene.correction
        self.path = TickPath.resolve(path)
        self.cams = [c for c in scene.cameras if c.real]
        if not self.cams:
            raise CorrectionError("scene has no real camera: nothing to correct from")
        sizes = {(c.width, c.height) for c in self.cams}
        if len(sizes) != 1:
            raise CorrectionError(f"real cameras must share one image size, got {sorted(sizes)}")
        if self.cfg.loss not in self.LOSSES:
            raise CorrectionError(f"correction.loss: {self.cfg.loss!r} is not one of "
                                  f"{sorted(self.LOSSES)}")
        self.W, self.H = sizes.pop()
        self.C, self.npix = len(self.cams), self.W * self.H
        self.device = wp.get_device(device)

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
        self.inputs, self.outputs = InputLayout(nb, self.C), OutputLayout(nb, self.C)

        def arr(a, dtype):
            return wp.array(np.ascontiguousarray(a, np.float32), dtype=dtype, device=d)

        # local Gaussian poses relative to each body's COM frame-of-origin orientation
        self.w_mean_local = arr(g.mean[self.dyn_idx] - self.ipos[self.dyn_slot], wp.vec3)
        self.w_quat_local = arr(g.quat[self.dyn_idx], wp.vec4)

        self.w_scales_s = arr(g.scale[self.static_idx] if ns else [[1e-3] * 3], wp.vec3)
        self.w_opac_s = arr(g.opacity[self.static_idx] if ns else [0.0], float)
        self.w_col_s = arr(g.color[self.static_idx] if ns else np.zeros((1, 3)), wp.vec3)
        # the arm's pixels, for the margin around it: its Gaussians drawn white, others black
        root = model.body_rootid[idx.tool_body]
        arm = (model.body_rootid[g.body[self.static_idx]] == root) if ns else np.zeros(1, bool)
        self.robot_margin_px = int(round(self.cfg.robot_margin * self.W)) if arm.any() else 0
        if self.robot_margin_px > 0:
            self.w_arm_col = arr(np.repeat(arm[:, None].astype(np.float32), 3, 1), wp.vec3)
            self.arm_rows = wp.zeros(self.C * self.npix, dtype=float, device=d)
        self.w_scales_d = arr(g.scale[self.dyn_idx], wp.vec3)
        self.w_opac_d = arr(g.opacity[self.dyn_idx], float)
        self.w_col_d = arr(g.color[self.dyn_idx], wp.vec3)
        self.w_slot = wp.array(self.dyn_slot.astype(np.int32), dtype=int, device=d)
        # on CUDA the per-tick work (static layer included) is one captured graph: the
        # rasterizers must not read their overlap counts back, so they sort a fixed
        # capacity (grown, and the graphs re-captured, when a tick reports an overflow)
        self._use_graphs = self.device.is_cuda if graphs is None else graphs
        self._fixed = self._use_graphs  # stays set if a capture fails and graphs go off
        # the static layer covers most tiles: only the corrected bodies' rasterizer culls
        self.r_static = self._rasterizer(max(ns, 1), self.STATIC_CAPACITY_PER_RECORD
                                         * self.C * max(ns, 1), cull=False)
        self.r_dyn = self._rasterizer(nd, self.DYN_CAPACITY_PER_RECORD * self.C * nd,
                                      cull=self.path.cull_tiles)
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
        # the fused path makes each pixel's gradient where it is used: no gradient image
        self.grad_img = (None if self.path.fused_loss
                         else wp.zeros(self.C * self.npix, dtype=wp.vec3, device=d))
        # online appearance refinement (off at rate 0): the static render and its residual
        self.appearance_rate = float(self.cfg.appearance_rate)
        if self.appearance_rate > 0:
            self.bg_base = wp.full(self.C * self.npix, wp.vec3(-1.0, -1.0, -1.0),
                                   dtype=wp.vec3, device=d)
            self.bg_resid = wp.zeros(self.C * self.npix, dtype=wp.vec3, device=d)
        # the sums every refinement iteration starts from zero (one memset when batched)
        self._sums = ZeroGroup([(self.C, float), ((self.C, 3), float), ((self.C, 3), float),
                                ((nb, 6), float)], d, self.path.batch_zero)
        self.loss, self.ro, self.rr, self.pose_grad = self._sums.arrays
        self.gain = wp.ones((self.C, 3), dtype=float, device=d)
        self.weight = wp.zeros(self.C, dtype=float, device=d)
        # the estimate lives on the device; the host gets a copy once per tick
        self.est_com, self.twin_com = (wp.zeros(nb, dtype=wp.vec3, device=d) for _ in "ab")
        self.est_quat, self.twin_quat = (wp.zeros(nb, dtype=wp.vec4, device=d) for _ in "ab")
        self.adam_m, self.adam_v = (wp.zeros((nb, 6), dtype=float, device=d) for _ in "ab")
        self.w_dof_mask = arr(self.dof_mask, float)
        self.w_lr = arr([self.cfg.lr_pos] * 3 + [self.cfg.lr_rot] * 3, float)
        self.flags = wp.zeros(1, dtype=int, device=d)
        self.tick_in = wp.zeros(self.inputs.size, dtype=float, device=d)
        self.tick_out = wp.zeros(self.outputs.size, dtype=float, device=d)
        # their host ends, pinned on CUDA: both copies are async, so a launched tick runs
        # on while the host goes on (collect() waits for it)
        self.tick_in_host = wp.zeros(self.inputs.size, dtype=float, device="cpu", pinned=pinned)
        self.tick_out_host = wp.zeros(self.outputs.size, dtype=float, device="cpu",
                                      pinned=pinned)
        self._done = wp.Event(d) if d.is_cuda else None
        self._pending: tuple[bool, bool] | None = None  # (refine, static) of a launched tick
        self._graphs: dict[str, object] = {}
        self.means_d = wp.zeros(nd, dtype=wp.vec3, device=d)
        self.quats_d = wp.zeros(nd, dtype=wp.vec4, device=d)
        self.means_s = wp.zeros(max(ns, 1), dtype=wp.vec3, device=d)
        self.quats_s = wp.zeros(max(ns, 1), dtype=wp.vec4, device=d)
        self.Ts = np.stack([c.T for c in self.cams])
        self.Ks = np.stack([c.K for c in self.cams])
        self._apply_cameras()
        self._static_q: np.ndarray | None = None  # robot q the static layer was drawn at

    # ------------------------------------------------------------ inputs
    def twin_pose(self, body_pos: np.ndarray, body_quat: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """(COM, quat) of the corrected bodies from every body's origin pose."""
        pos, quat = body_pos[self.bodies], body_quat[self.bodies]
        return pos + quat_rotate(quat, self.ipos), quat

    def _apply_cameras(self) -> None:
        views, Ks = np.linalg.inv(self.Ts), raster_intrinsics(self.Ks)
        self.r_static.set_cameras(views, Ks)
        self.r_dyn.set_cameras(views, Ks)

    def set_camera(self, k: int, T_world_cam: np.ndarray, K: np.ndarray) -> bool:
        """New calibration of real camera ``k``; returns whether it changed anything."""
        if np.allclose(self.Ts[k], T_world_cam) and np.allclose(self.Ks[k], K):
            return False
        old = self.Ts[k].copy(), self.Ks[k].copy()
        self.Ts[k], self.Ks[k] = T_world_cam, K
        try:
            self._apply_cameras()
        except (ValueError, np.linalg.LinAlgError) as e:  # RasterizerError is a ValueError
            # refused as a whole: the cameras keep the calibration they had
            self.Ts[k], self.Ks[k] = old
            self._apply_cameras()
            raise CorrectionError(f"calibration refused: {e}") from None
        self._static_q = None  # the static layer must be re-rendered for the new view
        return True

    def stage_frame(self, k: int, img: np.ndarray) -> None:
        """Put camera ``k``'s new (H, W, 3) uint8 frame in the pinned staging buffer."""
        n3 = self.npix * 3
        # the bytes go up as they came (a quarter of float32's); a kernel converts
        self._raw_np[k * n3:(k + 1) * n3] = img.reshape(-1)

    def upload_frames(self) -> None:
        """Copy the staged frames to the device (async from pinned memory)."""
        wp.copy(self.raw, self.raw_host)

    def _stage_links(self, link_pos: np.ndarray, link_quat: np.ndarray) -> None:
        """Upload the link poses the static layer is posed from (async, from pinned memory)."""
        self._link_pos_np[0] = link_pos
        self._link_quat_np[0] = link_quat
        wp.copy(self.link_pos, self.link_pos_host)
        wp.copy(self.link_quat, self.link_quat_host)

    def static_stale(self, q: np.ndarray) -> bool:
        """Whether the static layer must be redrawn for the robot at ``q``."""
        return self._static_q is None or np.abs(q - self._static_q).max() > self.STATIC_REDRAW_RAD

    # ------------------------------------------------------------ rendering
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
        if self.appearance_rate > 0:
            wp.launch(ck.static_layer_refined, dim=self.C * self.npix, device=d,
                      inputs=[rgb.flatten(), alpha.flatten(), depth.flatten(), self.user_mask,
                              self.bg_base, self.bg_resid],
                      outputs=[self.r_dyn.bg, self.r_dyn.bg_depth, self.mask])
        else:
            wp.launch(ck.static_layer, dim=self.C * self.npix, device=d,
                      inputs=[rgb.flatten(), alpha.flatten(), depth.flatten(), self.user_mask],
                      outputs=[self.r_dyn.bg, self.r_dyn.bg_depth, self.mask])
        if self.robot_margin_px > 0:
            # the same rasterizer again (its layer is already copied out), the arm alone
            cover, _, _ = self.r_static.forward(self.means_s, self.quats_s, self.w_scales_s,
                                                self.w_opac_s, self.w_arm_col)
            r = self.robot_margin_px
            wp.launch(ck.robot_cover_rows, dim=self.C * self.npix, device=d,
                      inputs=[cover.flatten(), self.W, r], outputs=[self.arm_rows])
            wp.launch(ck.robot_margin_mask, dim=self.C * self.npix, device=d,
                      inputs=[self.arm_rows, self.W, self.H, r], outputs=[self.mask])

    def _rasterizer(self, n: int, capacity: int, cull: bool) -> Rasterizer:
        """A rasterizer of ``n`` Gaussians (fixed capacity when graphs are used)."""
        return Rasterizer(n, self.C, self.W, self.H, device=self.device,
                          capacity=max(capacity, 1 << 16) if self._fixed else None,
                          capturable=self._fixed, cull_tiles=cull,
                          batch_zero=self.path.batch_zero)

    def _grow(self, which: str) -> None:
        """Replace a rasterizer by one with room for the last tick's overlaps."""
        old = getattr(self, which)
        need = old.num_intersections()
        log.warning("correction: %d Gaussian-tile overlaps exceeded the capacity %d; "
                    "growing it and re-capturing", need, old.capacity)
        new = self._rasterizer(old.G, 2 * max(need, old.capacity), cull=old.cull_tiles)
        new.set_cameras(old.viewmats, old.Ks)
        wp.copy(new.bg, old.bg)
        wp.copy(new.bg_depth, old.bg_depth)
        setattr(self, which, new)
        self._graphs.clear()  # they hold the old buffers

    # ------------------------------------------------------------ device passes
    def _begin_ops(self) -> None:
        li = self.inputs
        wp.launch(ck.begin_tick, dim=1, device=self.device,
                  inputs=[self.tick_in, self.C, len(self.bodies), li.com, li.quat, li.init,
                          self.weight, self.twin_com, self.twin_quat, self.est_com,
                          self.est_quat, self.adam_m, self.adam_v, self.w_dof_mask,
                          self.TRUST_M, self.TRUST_RAD, self.flags])

    def _pack_ops(self) -> None:
        lo = self.outputs
        wp.launch(ck.pack_tick, dim=1, device=self.device,
                  inputs=[self.est_com, self.est_quat, self.loss, self.gain, self.flags,
                          self.r_dyn.overflow, self.r_static.overflow, len(self.bodies),
                          self.C, lo.com, lo.quat, lo.loss, lo.gain, lo.flags],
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
            # loss, exposure sums, pose gradient (one memset when batched)
            self._sums.zero()
            wp.launch(ck.pose_gaussians, dim=len(self.dyn_idx), device=d,
                      inputs=[self.w_slot, self.w_mean_local, self.w_quat_local, self.est_com,
                              self.est_quat], outputs=[self.means_d, self.quats_d])
            rgb, alpha, _ = self.r_dyn.forward(self.means_d, self.quats_d, self.w_scales_d,
                                               self.w_opac_d, self.w_col_d)
            flat = rgb.flatten()
            if it == 0:  # exposure compensation from the first render of the tick
                wp.launch(ck.gain_sums, dim=(self.C, ck.REDUCE_THREADS), device=d,
                          inputs=[flat, self.obs, self.npix, self.mask],
                          outputs=[self.ro, self.rr])
                wp.launch(ck.exposure_gain, dim=(self.C, 3), device=d,
                          inputs=[self.ro, self.rr], outputs=[self.gain])
            if self.path.fused_loss:
                self.r_dyn.backward_photometric(self.obs, self.mask, self.gain, self.weight,
                                                kind, self.HUBER, self.loss)
            else:
                wp.launch(ck.photometric, dim=(self.C, ck.REDUCE_THREADS), device=d,
                          inputs=[flat, self.obs, self.npix, self.mask, self.gain,
                                  self.weight, kind, self.HUBER],
                          outputs=[self.grad_img, self.loss])
                self.r_dyn.backward(self.grad_img)
            wp.launch(ck.pose_grad, dim=len(self.dyn_idx), device=d,
                      inputs=[self.w_slot, self.means_d, self.quats_d, self.r_dyn.grad_means,
                              self.r_dyn.grad_quats, self.est_com], outputs=[self.pose_grad])
            t = it + 1  # Adam's bias correction restarts every tick, its moments do not
            wp.launch(ck.adam_step, dim=len(self.bodies), device=d,
                      inputs=[self.pose_grad, self.w_dof_mask, self.w_lr, b1, b2,
                              1.0 - b1**t, 1.0 - b2**t, self.adam_m, self.adam_v,
                              self.est_com, self.est_quat, self.twin_com, self.twin_quat,
                              self.TRUST_M, self.TRUST_RAD, self.flags])
        if self.appearance_rate > 0 and cfg.iterations > 0:
            # where the last render drew no corrected body, the frame teaches the static layer
            wp.launch(ck.refine_background, dim=n, device=d,
                      inputs=[self.obs, alpha.flatten(), self.mask, self.gain, self.weight,
                              self.npix, self.appearance_rate, self.bg_base, self.bg_resid],
                      outputs=[self.r_dyn.bg])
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

    def _launch(self, weights: np.ndarray, com: np.ndarray, quat: np.ndarray, init: bool,
                refine: bool, static: bool = False) -> None:
        """Queue the tick on the device: inputs up, the graph, outputs down (all async).

        ``static``: redraw the static layer first (the link poses are staged)."""
        self.tick_in_host.numpy()[:] = self.inputs.pack(weights, com, quat, init)
        wp.copy(self.tick_in, self.tick_in_host)
        if refine and static:
            self._replay("refine_static", self._refine_static_ops)
        elif refine:
            self._replay("refine", self._refine_ops)
        else:
            self._replay("hold", self._hold_ops)
        wp.copy(self.tick_out_host, self.tick_out)
        if self._done is not None:
            wp.get_stream(self.device).record_event(self._done)

    def _read(self) -> EstimatorOutput:
        """The launched tick's outputs, once the device has finished it."""
        if self._done is not None:
            wp.synchronize_event(self._done)
        return self.outputs.read(self.tick_out_host.numpy().astype(np.float64))

    def _run_tick(self, weights: np.ndarray, com: np.ndarray, quat: np.ndarray, init: bool,
                  refine: bool, static: bool = False) -> EstimatorOutput:
        """Upload the tick's inputs, run it on the device, read its outputs (one copy each)."""
        self._launch(weights, com, quat, init, refine, static)
        return self._read()

    # ------------------------------------------------------------ the tick
    def launch(self, weights: np.ndarray, com: np.ndarray, quat: np.ndarray, init: bool,
               refine: bool, q: np.ndarray, link_pos: np.ndarray, link_quat: np.ndarray
               ) -> None:
        """Start one device tick: refine on the staged frames (``refine``) or hold.

        ``weights`` (C,) 1 for a fresh camera; ``com``/``quat`` the twin's pose of the
        corrected bodies; ``init`` restarts the estimate from it; the robot's ``q`` and
        the link poses redraw the static layer when a refinement needs it. The tick runs
        on the device until ``collect()``; the staging buffers (frames, links) must not
        be written before then."""
        if self._pending is not None:
            raise RuntimeError("the previous device tick was not collected")
        # the static layer is redrawn, inside the tick's graph, when the robot has moved
        # since it was last drawn (it is only needed by refinements)
        static = refine and self.static_stale(q)
        if static:
            self._stage_links(link_pos, link_quat)
            self._static_q = np.array(q, np.float64)
        self._launch(weights, com, quat, init, refine, static)
        self._pending = (refine, static)

    def collect(self) -> EstimatorOutput | None:
        """Wait for the launched tick and return its outputs (None: none was launched)."""
        if self._pending is None:
            return None
        refine, static = self._pending
        self._pending = None
        out = self._read()
        out.refined = refine
        if refine and out.overflow_dyn:
            self._grow("r_dyn")  # this tick lost some overlaps; the next one will not
        if static and out.overflow_static:
            self._grow("r_static")
            self._static_q = None  # drawn with missing overlaps: draw it again
        return out

    def tick(self, weights: np.ndarray, com: np.ndarray, quat: np.ndarray, init: bool,
             refine: bool, q: np.ndarray, link_pos: np.ndarray,
             link_quat: np.ndarray) -> EstimatorOutput:
        """One device tick, waited for: ``launch`` then ``collect``."""
        self.launch(weights, com, quat, init, refine, q, link_pos, link_quat)
        out = self.collect()
        assert out is not None
        return out
