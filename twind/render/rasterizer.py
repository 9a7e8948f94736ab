"""Differentiable Gaussian-splat rasterizer: the public entry point and its buffer owner.

Two ways in:

* :class:`Rasterizer` works on ``wp.array``s and owns every buffer for a fixed
  number of Gaussians, cameras and image size, so the daemon's tick can call
  ``forward``/``backward`` without allocating (and capture them in a CUDA graph
  with ``capturable=True``).
* :func:`rasterize` is the gsplat-like convenience function: numpy arrays in,
  numpy images out; or torch tensors in, torch images out with autograd.

Conventions: quaternions (w, x, y, z), not necessarily normalised; ``scales`` are
standard deviations in metres (not log); ``opacities`` in [0, 1] (not logits);
``viewmats`` world-to-camera with OpenCV axes (x right, y down, z forward);
``Ks`` pinhole intrinsics where pixel (i, j) has its centre at (i + 0.5, j + 0.5).

Stages (see ``projection.py`` and ``composite.py``): EWA projection with a 0.3 px^2
low-pass dilation; a tile rectangle per Gaussian covering exactly the pixels where
its alpha can reach 1/255; one (tile, depth) key per overlap, radix-sorted; per
tile front-to-back compositing (alpha clamped at 0.99, skipped below 1/255, stop
when transmittance would fall below 1e-4); backward by hand for compositing and by
warp's generated adjoint for the projection. Optionally (``cull_tiles``) the tiles are
ordered on the device after the sort, those with Gaussians first, and the backward's
blocks for the others exit at once; ``backward_photometric`` computes the photometric
loss of the render inside the compositing backward (the correction's one pass per step).

Several worlds in one call: ``world_offsets`` (W+1,) splits the Gaussians into
worlds and ``cam_world`` (C,) says which world each camera sees.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import warp as wp

from .composite import (
    raster_bwd_kernel,
    raster_bwd_photometric_kernel,
    raster_fwd_kernel,
)
from .projection import (
    _KEY_SHIFT,
    BLOCK,
    DEPTH_BITS,
    TILE,
    emit_kernel,
    footprint_kernel,
    pad_keys_kernel,
    project_kernel,
    tile_order_kernel,
    tile_ranges_kernel,
)
from .scratch import ZeroGroup

__all__ = ["Rasterizer", "RasterizerError", "rasterize"]


class RasterizerError(ValueError):
    """Inputs the rasterizer cannot use; the message names the argument."""


@wp.kernel(enable_backward=False)
def _fill_bg_kernel(color: wp.array(dtype=wp.vec3), npix: int, bg: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    bg[i] = color[i // npix]


def _device(device: Any) -> wp.context.Device:
    wp.init()
    return wp.get_device(device)


class Rasterizer:
    """Forward and backward passes for fixed sizes; every buffer is allocated once here.

    ``forward`` returns views of owned output buffers (overwritten by the next
    call); ``backward`` fills ``grad_means``, ``grad_quats``, ``grad_scales``,
    ``grad_opacities`` and ``grad_colors``. Inputs are checked for type and size
    only (no NaN scan in the hot loop; :func:`rasterize` checks values).

    With ``capturable=True`` no call reads back to the host, so both can be recorded
    with ``wp.ScopedCapture``; the sort then always runs over ``capacity`` keys and an
    overflow only sets a flag (:meth:`overflowed`). Otherwise each forward reads the
    overlap count back (one small sync) and the key buffer grows as needed.

    ``cull_tiles``: each forward orders the tiles on the device, those some Gaussian
    touches first, and the backward passes launch only their blocks' work (the blocks of
    the others exit at once); worth it where the Gaussians cover few tiles (the
    correction's bodies), not for a whole scene. ``batch_zero``: the buffers cleared per
    pass are one allocation each for the forward and the backward, one memset apiece
    (off: one memset per buffer, the reference path).
    """

    def __init__(self, num_gaussians: int, num_cameras: int, width: int, height: int, *,
                 device: Any = None, world_offsets: np.ndarray | None = None,
                 cam_world: np.ndarray | None = None, near: float = 0.01, far: float = 100.0,
                 capacity: int | None = None, capturable: bool = False,
                 cull_tiles: bool = False, batch_zero: bool = True):
        for name, v in (("num_gaussians", num_gaussians), ("num_cameras", num_cameras),
                        ("width", width), ("height", height)):
            if not isinstance(v, int | np.integer) or v < 1:
                raise RasterizerError(f"{name}: must be a positive integer, got {v!r}")
        if not (math.isfinite(near) and math.isfinite(far) and 0 < near < far):
            raise RasterizerError(f"near/far: need 0 < near < far, got {near}, {far}")
        self.device = _device(device)
        self.G, self.C = int(num_gaussians), int(num_cameras)
        self.W, self.H = int(width), int(height)
        self.near, self.far = float(near), float(far)
        self.capturable = capturable
        self.cull_tiles, self.batch_zero = bool(cull_tiles), bool(batch_zero)
        offsets, cams = self._check_worlds(world_offsets, cam_world)
        self.num_worlds = len(offsets) - 1
        self.gmax = int(np.diff(offsets).max())
        self.tiles_x = (self.W + TILE - 1) // TILE
        self.tiles_y = (self.H + TILE - 1) // TILE
        self.tiles_per_cam = self.tiles_x * self.tiles_y
        self.ntiles = self.C * self.tiles_per_cam
        self.P = self.C * self.gmax
        self._end_bit = DEPTH_BITS + int(self.ntiles).bit_length()
        self._sentinel = self.ntiles * _KEY_SHIFT
        d, P, npix = self.device, self.P, self.C * self.H * self.W

        def z(n, dtype):
            return wp.zeros(n, dtype=dtype, device=d)

        self.world_offsets = wp.array(offsets, dtype=int, device=d)
        self.cam_world = wp.array(cams, dtype=int, device=d)
        self.viewmats = z(self.C, wp.mat44)
        self.Ks = z(self.C, wp.mat33)
        self._adj_viewmats = z(self.C, wp.mat44)
        self._adj_Ks = z(self.C, wp.mat33)
        # per record
        self.xy, self.conic = z(P, wp.vec2), z(P, wp.vec3)
        self.depth, self.opac, self.rgb = z(P, float), z(P, float), z(P, wp.vec3)
        self.valid, self.rect = z(P, int), z(P, wp.vec4i)
        self.ntile, self.offsets = z(P, int), z(P, int)
        # intersections
        if capacity is None:
            capacity = max(1 << 16, 8 * P)
        self._alloc_keys(int(capacity))
        self._alloc_tiles()
        # per pixel
        self.bg, self.bg_depth = z(npix, wp.vec3), wp.full(npix, math.inf, dtype=float, device=d)
        self.out_rgb = z(npix, wp.vec3)
        self.out_alpha, self.out_depth = z(npix, float), z(npix, float)
        self.t_final, self.last_k = z(npix, float), z(npix, int)
        self.g_alpha_zero, self.g_depth_zero = z(npix, float), z(npix, float)
        # gradients per record and per Gaussian, zeroed before every backward
        G = self.G
        self._grads = ZeroGroup([(P, wp.vec2), (P, wp.vec3), (P, float), (P, float),
                                 (P, wp.vec3), (G, wp.vec3), (G, wp.vec4), (G, wp.vec3),
                                 (G, float), (G, wp.vec3)], d, self.batch_zero)
        (self.v_xy, self.v_conic, self.v_depth, self.v_opac, self.v_rgb, self.grad_means,
         self.grad_quats, self.grad_scales, self.grad_opacities,
         self.grad_colors) = self._grads.arrays
        self._inputs: tuple | None = None

    def _alloc_tiles(self) -> None:
        """Per-tile buffers: the list ranges, the overflow flag and the active marks (zeroed
        every forward) and the tile order (when culling, from the marks' scan)."""
        n, d = self.ntiles, self.device
        self._tile_bufs = ZeroGroup([(n, int), (n, int), (1, int), (n, int)], d, self.batch_zero)
        self.tile_start, self.tile_end, self.overflow, self.tile_active = self._tile_bufs.arrays
        if self.cull_tiles:
            self.tile_scan = wp.zeros(n, dtype=int, device=d)
            self.tile_order = wp.zeros(n, dtype=int, device=d)
            self.num_active = self.tile_scan[n - 1:]  # the inclusive scan's total
        else:  # every tile, in index order (what the fused backward runs over then)
            self.tile_order = wp.array(np.arange(n, dtype=np.int32), dtype=int, device=d)
            self.num_active = wp.array([n], dtype=int, device=d)

    # ------------------------------------------------------------ configuration
    def _check_worlds(self, world_offsets, cam_world) -> tuple[np.ndarray, np.ndarray]:
        offsets = (np.array([0, self.G]) if world_offsets is None
                   else np.asarray(world_offsets, dtype=np.int64).ravel())
        if (len(offsets) < 2 or offsets[0] != 0 or offsets[-1] != self.G
                or (np.diff(offsets) < 0).any()):
            raise RasterizerError(f"world_offsets: must rise from 0 to num_gaussians={self.G}, "
                                  f"got {offsets.tolist()}")
        if np.diff(offsets).max() < 1:
            raise RasterizerError("world_offsets: every world is empty")
        nworld = len(offsets) - 1
        cams = (np.zeros(self.C, dtype=np.int64) if cam_world is None
                else np.asarray(cam_world, dtype=np.int64).ravel())
        if cams.shape != (self.C,) or (cams < 0).any() or (cams >= nworld).any():
            raise RasterizerError(f"cam_world: need {self.C} world indices in [0, {nworld}), "
                                  f"got {cams.tolist()}")
        return offsets.astype(np.int32), cams.astype(np.int32)

    def set_worlds(self, world_offsets: np.ndarray, cam_world: np.ndarray) -> None:
        """Re-split the Gaussians into worlds (no world may exceed the initial largest)."""
        offsets, cams = self._check_worlds(world_offsets, cam_world)
        if len(offsets) - 1 != self.num_worlds or np.diff(offsets).max() > self.gmax:
            raise RasterizerError(f"world_offsets: need {self.num_worlds} worlds of at most "
                                  f"{self.gmax} Gaussians")
        self.world_offsets.assign(offsets)
        self.cam_world.assign(cams)

    def set_cameras(self, viewmats: np.ndarray | wp.array, Ks: np.ndarray | wp.array) -> None:
        """Copy world-to-camera matrices (C, 4, 4) and intrinsics (C, 3, 3) into the buffers."""
        if isinstance(viewmats, wp.array):
            wp.copy(self.viewmats, viewmats)
        else:
            v = np.asarray(viewmats, dtype=np.float32)
            if v.shape != (self.C, 4, 4) or not np.isfinite(v).all():
                raise RasterizerError(f"viewmats: need finite ({self.C}, 4, 4), got {v.shape}")
            self.viewmats.assign(v)
        if isinstance(Ks, wp.array):
            wp.copy(self.Ks, Ks)
        else:
            k = np.asarray(Ks, dtype=np.float32)
            if k.shape != (self.C, 3, 3) or not np.isfinite(k).all():
                raise RasterizerError(f"Ks: need finite ({self.C}, 3, 3), got {k.shape}")
            if (k[:, 0, 0] <= 0).any() or (k[:, 1, 1] <= 0).any():
                raise RasterizerError("Ks: focal lengths must be > 0")
            self.Ks.assign(k)

    def set_background(self, color: np.ndarray | None = None, depth: np.ndarray | None = None
                       ) -> None:
        """Background: a colour (3,), one per camera (C, 3) or an image (C, H, W, 3); an
        optional depth image (C, H, W) makes it an opaque layer that hides what lies behind
        (use inf where there is none)."""
        C, H, W = self.C, self.H, self.W
        if color is None:
            self.bg.zero_()
        else:
            b = np.asarray(color, dtype=np.float32)
            if b.shape == (3,):
                b = np.broadcast_to(b, (C, 3))
            if b.shape == (C, 3):
                tmp = wp.array(np.ascontiguousarray(b), dtype=wp.vec3, device=self.device)
                wp.launch(_fill_bg_kernel, dim=C * H * W, inputs=[tmp, H * W, self.bg],
                          device=self.device)
            elif b.shape == (C, H, W, 3):
                self.bg.assign(b.reshape(-1, 3))
            else:
                raise RasterizerError(f"background: need (3,), ({C}, 3) or ({C}, {H}, {W}, 3), "
                                      f"got {b.shape}")
            if not np.isfinite(b).all():
                raise RasterizerError("background: must be finite")
        if depth is None:
            self.bg_depth.fill_(math.inf)
        else:
            z = np.asarray(depth, dtype=np.float32)
            if z.shape != (C, H, W) or np.isnan(z).any():
                raise RasterizerError(f"background_depth: need ({C}, {H}, {W}) without NaN, "
                                      f"got {z.shape}")
            self.bg_depth.assign(z.reshape(-1))

    def _alloc_keys(self, capacity: int) -> None:
        self.capacity = capacity
        # radix_sort_pairs needs room for 2 * count elements
        self.keys = wp.zeros(2 * capacity, dtype=wp.int64, device=self.device)
        self.vals = wp.zeros(2 * capacity, dtype=int, device=self.device)

    # ------------------------------------------------------------ passes
    def _check_inputs(self, means, quats, scales, opacities, colors) -> None:
        for name, a, dt in (("means", means, wp.vec3), ("quats", quats, wp.vec4),
                            ("scales", scales, wp.vec3), ("opacities", opacities, wp.float32),
                            ("colors", colors, wp.vec3)):
            if not isinstance(a, wp.array) or a.ndim != 1 or a.shape[0] != self.G:
                raise RasterizerError(f"{name}: need a 1-D wp.array of {self.G} elements")
            if a.dtype != dt:
                raise RasterizerError(f"{name}: dtype must be {dt.__name__}, "
                                      f"got {a.dtype.__name__}")
            if a.device != self.device:
                raise RasterizerError(f"{name}: on {a.device}, rasterizer on {self.device}")

    def forward(self, means: wp.array, quats: wp.array, scales: wp.array, opacities: wp.array,
                colors: wp.array) -> tuple[wp.array, wp.array, wp.array]:
        """Render every camera; returns views rgb (C, H, W) vec3, alpha (C, H, W), depth."""
        self._check_inputs(means, quats, scales, opacities, colors)
        d = self.device
        self._inputs = (means, quats, scales, opacities, colors)
        wp.launch(project_kernel, dim=(self.C, self.gmax), device=d,
                  inputs=[means, quats, scales, opacities, colors, self.viewmats, self.Ks,
                          self.cam_world, self.world_offsets, self.gmax, self.W, self.H,
                          self.near, self.far],
                  outputs=[self.xy, self.conic, self.depth, self.opac, self.rgb, self.valid])
        wp.launch(footprint_kernel, dim=self.P, device=d,
                  inputs=[self.xy, self.conic, self.opac, self.valid, self.W, self.H,
                          self.tiles_x, self.tiles_y], outputs=[self.rect, self.ntile])
        wp.utils.array_scan(self.ntile, self.offsets, inclusive=True)
        if self.capturable:
            count = self.capacity
            wp.launch(pad_keys_kernel, dim=self.capacity, device=d,
                      inputs=[self.offsets, self.P - 1, wp.int64(self._sentinel)],
                      outputs=[self.keys, self.vals])
        else:
            count = int(self.offsets[self.P - 1 : self.P].numpy()[0])
            if count > self.capacity:
                self._alloc_keys(int(count * 1.5) + 1024)
        self._tile_bufs.zero()  # overflow, tile ranges (and active marks)
        wp.launch(emit_kernel, dim=self.P, device=d,
                  inputs=[self.rect, self.ntile, self.offsets, self.depth, self.gmax,
                          self.tiles_x, self.tiles_per_cam, self.near, self.far, self.capacity],
                  outputs=[self.keys, self.vals, self.overflow])
        if count > 0:
            wp.utils.radix_sort_pairs(self.keys, self.vals, count, 0, self._end_bit)
            self._tile_ranges(count)
        if self.cull_tiles:
            wp.utils.array_scan(self.tile_active, self.tile_scan, inclusive=True)
            wp.launch(tile_order_kernel, dim=self.ntiles, device=d,
                      inputs=[self.tile_active, self.tile_scan, self.ntiles],
                      outputs=[self.tile_order])
        wp.launch(raster_fwd_kernel, dim=(self.ntiles, BLOCK), block_dim=BLOCK, device=d,
                  inputs=[self.tile_order, self.tile_start, self.tile_end, self.vals, self.xy,
                          self.conic, self.opac, self.rgb, self.depth, self.bg, self.bg_depth,
                          self.W, self.H, self.tiles_x, self.tiles_per_cam],
                  outputs=[self.out_rgb, self.out_alpha, self.out_depth, self.t_final,
                           self.last_k])
        shape = (self.C, self.H, self.W)
        return (self.out_rgb.reshape(shape), self.out_alpha.reshape(shape),
                self.out_depth.reshape(shape))

    def _tile_ranges(self, count: int) -> None:
        """Every tile's [start, end) in the sorted keys and its active mark."""
        wp.launch(tile_ranges_kernel, dim=count, device=self.device,
                  inputs=[self.keys, self.offsets, self.P - 1, self.capacity, self.ntiles],
                  outputs=[self.tile_start, self.tile_end, self.tile_active])

    def backward(self, grad_rgb: wp.array, grad_alpha: wp.array | None = None,
                 grad_depth: wp.array | None = None) -> None:
        """Gradients of a loss given d loss / d outputs (same shapes as ``forward``'s).

        Uses the arrays the last ``forward`` was given: they must not change in between.
        """
        if self._inputs is None:
            raise RasterizerError("backward: call forward first")
        npix = self.C * self.H * self.W
        g_rgb = self._flat_grad("grad_rgb", grad_rgb, wp.vec3, npix)
        g_alpha = (self.g_alpha_zero if grad_alpha is None
                   else self._flat_grad("grad_alpha", grad_alpha, wp.float32, npix))
        g_depth = (self.g_depth_zero if grad_depth is None
                   else self._flat_grad("grad_depth", grad_depth, wp.float32, npix))
        self._grads.zero()
        v = [self.v_xy, self.v_conic, self.v_opac, self.v_rgb, self.v_depth]
        common = [self.vals, self.xy, self.conic, self.opac, self.rgb, self.depth, self.bg,
                  self.bg_depth, self.W, self.H, self.tiles_x, self.tiles_per_cam]
        wp.launch(raster_bwd_kernel, dim=(self.ntiles, BLOCK), block_dim=BLOCK,
                  device=self.device,
                  inputs=[self.tile_order, self.num_active, self.tile_start, *common,
                          self.out_depth, self.t_final, self.last_k, g_rgb, g_alpha, g_depth],
                  outputs=v)
        self._project_backward()

    def backward_photometric(self, obs: wp.array, mask: wp.array, gain: wp.array,
                             weight: wp.array, loss_kind: int, huber: float,
                             loss: wp.array) -> None:
        """The photometric loss of the last forward's rgb against ``obs`` and its gradients
        in one pass: the loss of each camera is *added* to ``loss`` (C,), zero it first;
        the gradients land where :meth:`backward` puts them.

        Per pixel, as ``correction.kernels.photometric``: ``gain`` (C, 3) scales the
        render, ``mask`` (C*H*W,) selects the compared pixels, ``weight`` (C,) scales a
        camera's gradient (not its loss); ``loss_kind`` 0 L1, 1 L2, 2 Huber (``huber``
        its threshold). The per-pixel gradient is made in the compositing backward that
        consumes it, so no gradient image is written or read."""
        if self._inputs is None:
            raise RasterizerError("backward_photometric: call forward first")
        npix = self.C * self.H * self.W
        for name, a, dt, n in (("obs", obs, wp.vec3, npix), ("mask", mask, wp.float32, npix),
                               ("gain", gain, wp.float32, 3 * self.C),
                               ("weight", weight, wp.float32, self.C),
                               ("loss", loss, wp.float32, self.C)):
            if not isinstance(a, wp.array) or a.dtype != dt or a.size != n:
                raise RasterizerError(f"{name}: need a wp.array of {n} {dt.__name__}")
            if a.device != self.device:
                raise RasterizerError(f"{name}: on {a.device}, rasterizer on {self.device}")
        if gain.ndim != 2:
            raise RasterizerError(f"gain: need a ({self.C}, 3) array")
        self._grads.zero()
        wp.launch(raster_bwd_photometric_kernel, dim=(self.ntiles, BLOCK), block_dim=BLOCK,
                  device=self.device,
                  inputs=[self.tile_order, self.num_active, self.tile_start, self.vals,
                          self.xy, self.conic, self.opac, self.rgb, self.depth, self.bg,
                          self.bg_depth, self.W, self.H, self.tiles_x, self.tiles_per_cam,
                          self.out_rgb, self.t_final, self.last_k, obs.flatten(),
                          mask.flatten(), gain, weight, int(loss_kind), float(huber), loss],
                  outputs=[self.v_xy, self.v_conic, self.v_opac, self.v_rgb, self.v_depth])
        self._project_backward()

    def _project_backward(self) -> None:
        """The projection's adjoint: record gradients to the Gaussians' parameters."""
        d = self.device
        means, quats, scales, opacities, colors = self._inputs
        wp.launch(project_kernel, dim=(self.C, self.gmax), device=d, adjoint=True,
                  inputs=[means, quats, scales, opacities, colors, self.viewmats, self.Ks,
                          self.cam_world, self.world_offsets, self.gmax, self.W, self.H,
                          self.near, self.far],
                  outputs=[self.xy, self.conic, self.depth, self.opac, self.rgb, self.valid],
                  adj_inputs=[self.grad_means, self.grad_quats, self.grad_scales,
                              self.grad_opacities, self.grad_colors, self._adj_viewmats,
                              self._adj_Ks, None, None, 0, 0, 0, 0.0, 0.0],
                  adj_outputs=[self.v_xy, self.v_conic, self.v_depth, self.v_opac, self.v_rgb,
                               None])

    def _flat_grad(self, name: str, a: wp.array, dtype, npix: int) -> wp.array:
        if not isinstance(a, wp.array) or a.dtype != dtype or a.size != npix:
            raise RasterizerError(f"{name}: need a wp.array of {npix} {dtype.__name__}")
        if a.device != self.device:
            raise RasterizerError(f"{name}: on {a.device}, rasterizer on {self.device}")
        if not a.is_contiguous:
            raise RasterizerError(f"{name}: must be contiguous")
        return a.reshape(npix) if a.ndim != 1 else a

    # ------------------------------------------------------------ diagnostics
    def num_intersections(self) -> int:
        """Gaussian-tile overlaps of the last forward (reads back to the host)."""
        return int(self.offsets[self.P - 1 : self.P].numpy()[0])

    def overflowed(self) -> bool:
        """True when the last forward had more overlaps than ``capacity`` (some were dropped)."""
        return bool(self.overflow.numpy()[0])

    def tile_pairs(self) -> int:
        """Pixel-Gaussian pairs the last forward could visit (sum over tiles of 256 x list
        length); the work model used by the benchmark."""
        s, e = self.tile_start.numpy(), self.tile_end.numpy()
        return int((e - s).sum()) * BLOCK


# ---------------------------------------------------------------- entry point
def _as_np(name: str, a: Any, shape: tuple) -> np.ndarray:
    x = np.asarray(a, dtype=np.float32)
    if x.shape != shape:
        raise RasterizerError(f"{name}: need shape {shape}, got {x.shape}")
    if not np.isfinite(x).all():
        raise RasterizerError(f"{name}: must be finite")
    return np.ascontiguousarray(x)


def check_shapes(means, quats, scales, opacities, colors, viewmats, Ks, width, height
                 ) -> tuple[int, int]:
    """Validate the shapes of rasterize()'s inputs; returns (G, C)."""
    G = int(means.shape[0]) if means.ndim == 2 else -1
    if means.ndim != 2 or means.shape[1] != 3 or G < 1:
        raise RasterizerError(f"means: need shape (G, 3) with G >= 1, got {tuple(means.shape)}")
    for name, a, shp in (("quats", quats, (G, 4)), ("scales", scales, (G, 3)),
                         ("opacities", opacities, (G,)), ("colors", colors, (G, 3))):
        if tuple(a.shape) != shp:
            raise RasterizerError(f"{name}: need shape {shp}, got {tuple(a.shape)}")
    C = int(viewmats.shape[0]) if viewmats.ndim == 3 else -1
    if viewmats.ndim != 3 or tuple(viewmats.shape[1:]) != (4, 4) or C < 1:
        raise RasterizerError(f"viewmats: need shape (C, 4, 4), got {tuple(viewmats.shape)}")
    if tuple(Ks.shape) != (C, 3, 3):
        raise RasterizerError(f"Ks: need shape ({C}, 3, 3), got {tuple(Ks.shape)}")
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int | np.integer) or v < 1:
            raise RasterizerError(f"{name}: must be a positive integer, got {v!r}")
    return G, C


def rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width: int, height: int,
              background=None, near: float = 0.01, far: float = 100.0, *,
              background_depth=None, world_offsets=None, cam_world=None, device: Any = None):
    """Render (C, H, W, 3) rgb, (C, H, W) alpha and (C, H, W) expected depth.

    numpy inputs give numpy outputs (forward only, on ``device``, default warp's);
    torch tensors give torch outputs that backpropagate into means, quats, scales,
    opacities and colors.
    """
    if type(means).__module__.split(".")[0] == "torch":
        from .torch_op import rasterize_torch

        return rasterize_torch(means, quats, scales, opacities, colors, viewmats, Ks, width,
                               height, background=background, near=near, far=far,
                               background_depth=background_depth, world_offsets=world_offsets,
                               cam_world=cam_world)
    arrs = [np.asarray(a, dtype=np.float32) for a in (means, quats, scales, opacities, colors,
                                                     viewmats, Ks)]
    G, C = check_shapes(*arrs, width, height)
    means, quats, scales, opacities, colors, viewmats, Ks = (
        _as_np(n, a, a.shape) for n, a in zip(
            ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks"), arrs))
    r = Rasterizer(G, C, width, height, device=device, world_offsets=world_offsets,
                   cam_world=cam_world, near=near, far=far)
    r.set_cameras(viewmats, Ks)
    r.set_background(background, background_depth)
    dev = r.device
    rgb, alpha, depth = r.forward(wp.array(means, dtype=wp.vec3, device=dev),
                                  wp.array(quats, dtype=wp.vec4, device=dev),
                                  wp.array(scales, dtype=wp.vec3, device=dev),
                                  wp.array(opacities, dtype=float, device=dev),
                                  wp.array(colors, dtype=wp.vec3, device=dev))
    return (rgb.numpy().reshape(C, height, width, 3), alpha.numpy(), depth.numpy())
