"""Visual-hull carving of one masked object, and filling the hull with spheres.

A voxel survives a view unless the view shows it is empty: its centre projects onto a
pixel outside the object's mask that nothing hides (``known``, and with depth: nothing
nearer than the voxel), or, with depth, onto the object in front of which the voxel
floats. Voxels below the ground are pruned; the largest connected piece is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .capture import Capture, CaptureError
from .ground import Ground


@dataclass
class VoxelHull:
    """Occupied voxels of an axis-aligned world grid: centre of voxel (i, j, k) is
    ``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel``."""

    occ: np.ndarray  # (nx, ny, nz) bool
    origin: np.ndarray  # (3,) world corner of voxel (0, 0, 0)
    voxel: float

    def centres(self) -> np.ndarray:
        """World centres (N, 3) of the occupied voxels."""
        return self.origin + (np.argwhere(self.occ) + 0.5) * self.voxel

    @property
    def volume(self) -> float:
        """Occupied volume in m^3."""
        return float(self.occ.sum()) * self.voxel**3


MAX_VOXELS = 60_000_000  # ~1.5 GB of index arrays while carving


def _grid(lo: np.ndarray, hi: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    n = np.maximum(1, np.ceil((hi - lo) / voxel - 1e-9).astype(int))
    return lo, n


def _carve_points(capture: Capture, name: str, pts: np.ndarray, depth_margin: float
                  ) -> np.ndarray:
    """Which world points (N, 3) no view shows to be empty of object ``name`` and at least one
    view shows on its mask (a point no camera sees is not evidence of the object)."""
    keep = np.ones(len(pts), bool)
    seen_on = np.zeros(len(pts), bool)
    for v in capture.views:
        mask = v.masks.get(name)
        if mask is None:
            continue  # a view that did not segment this object says nothing about it
        w, h = v.size
        uv, z = v.project(pts)
        u = np.rint(uv[:, 0])
        r = np.rint(uv[:, 1])
        inside = (z > 0) & (u >= 0) & (u < w) & (r >= 0) & (r < h)
        idx = np.nonzero(inside)[0]
        ui, vi = u[idx].astype(int), r[idx].astype(int)
        on = mask[vi, ui]
        known = np.ones(len(idx), bool) if v.known is None else v.known[vi, ui]
        empty = ~on & known
        if v.depth is not None:
            d = v.depth[vi, ui]
            has = np.isfinite(d) & (d > 0)
            # the depth at the voxel's own sub-pixel ray where the surface is smooth there
            # (the nearest pixel's differs by half a pixel of a slanted top's slope)
            ds = _bilinear(v.depth, uv[idx])
            ok = np.isfinite(ds)
            d = np.where(ok, ds, d)
            # off the mask: empty unless something nearer hides the voxel
            empty &= ~(has & (d < z[idx] - depth_margin))
            # on the mask: the voxel floats in front of the surface the camera saw
            empty |= on & has & (z[idx] < d - depth_margin)
        keep[idx[empty]] = False
        seen_on[idx[on]] = True
    return keep & seen_on


def _bilinear(depth: np.ndarray, uv: np.ndarray, smooth: float = 0.005) -> np.ndarray:
    """Bilinear depth at (N, 2) pixel positions; NaN where the 4 pixels span an edge."""
    h, w = depth.shape
    u0 = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 2)
    fu, fv = np.clip(uv[:, 0] - u0, 0, 1), np.clip(uv[:, 1] - v0, 0, 1)
    q = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]])
    out = ((1 - fv) * ((1 - fu) * q[0] + fu * q[1]) + fv * ((1 - fu) * q[2] + fu * q[3]))
    bad = ~np.isfinite(q).all(axis=0) | (q <= 0).any(axis=0) | (np.ptp(q, axis=0) > smooth)
    return np.where(bad, np.nan, out)


def carve(capture: Capture, name: str, ground: Ground, voxel: float = 0.001,
          bounds: tuple[np.ndarray, np.ndarray] | None = None, depth_margin: float = 0.0005,
          max_height: float = 0.3, chunk: int = 1_000_000) -> VoxelHull:
    """The visual hull of object ``name`` on a ``voxel`` grid whose layers start at the ground.

    ``bounds`` (world lo, hi corners) limit the search; by default it comes from the
    masked depth points, else from a coarse carve over the ground's extent.
    """
    if not any(name in v.masks for v in capture.views):
        raise CaptureError(f"object {name!r}: no view has a mask of it "
                           f"(objects: {capture.objects})")
    if voxel <= 0:
        raise CaptureError(f"voxel: must be > 0, got {voxel}")
    gz = ground.z
    if bounds is None:
        bounds = _bounds(capture, name, ground, depth_margin, max_height)
    lo, hi = np.asarray(bounds[0], float).copy(), np.asarray(bounds[1], float)
    lo[2] = max(lo[2], gz)  # layers start on the ground: bottom spheres can touch it
    lo[2] = gz + np.floor((lo[2] - gz) / voxel) * voxel
    lo, n = _grid(lo, hi, voxel)
    if int(np.prod(n)) > MAX_VOXELS:
        size = " x ".join(f"{k * voxel:.2f}" for k in n)
        raise CaptureError(f"object {name!r}: its search box is {size} m, {int(np.prod(n))} "
                           f"voxels of {voxel * 1e3:g} mm (at most {MAX_VOXELS}): its masks "
                           "leave too much of the cell uncarved; check them, or use a coarser "
                           "--voxel")
    ii = np.indices(tuple(n)).reshape(3, -1).T
    keep = np.zeros(len(ii), bool)
    for s in range(0, len(ii), chunk):
        pts = lo + (ii[s:s + chunk] + 0.5) * voxel
        ok = ground.height(pts) > 0
        ok[ok] = _carve_points(capture, name, pts[ok], depth_margin)
        keep[s:s + chunk] = ok
    occ = keep.reshape(tuple(n))
    lab, k = ndimage.label(occ)
    if k == 0:
        raise CaptureError(f"object {name!r}: the views carve its hull away entirely "
                           "(masks that disagree, or a bad calibration)")
    if k > 1:
        sizes = ndimage.sum(occ, lab, index=np.arange(1, k + 1))
        occ = lab == 1 + int(np.argmax(sizes))
    return VoxelHull(occ, lo, voxel)


def _bounds(capture: Capture, name: str, ground: Ground, depth_margin: float,
            max_height: float, pad: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    if capture.has_depth:
        pts = np.concatenate([v.points_world(v.masks[name]) for v in capture.views
                              if name in v.masks])
        if len(pts) >= 10:
            lo, hi = np.percentile(pts, [0.5, 99.5], axis=0)
            return lo - pad, hi + pad
    # no depth: a coarse carve over the seen ground finds the object
    c, h = ground.center, ground.half_size
    lo = np.array([c[0] - h[0], c[1] - h[1], ground.z])
    hi = np.array([c[0] + h[0], c[1] + h[1], ground.z + max_height])
    coarse = carve(capture, name, ground, voxel=0.005, bounds=(lo, hi),
                   depth_margin=depth_margin)
    pts = coarse.centres()
    return pts.min(axis=0) - pad, pts.max(axis=0) + pad


def pack_spheres(hull: VoxelHull, min_radius: float = 0.002, coverage: float = 0.98,
                 max_spheres: int = 400, reach: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """World centres (K, 3) and radii (K,) of spheres inside the hull covering it.

    Greedy on the distance transform: the uncovered voxel deepest inside the hull gets
    the largest sphere that stays inside, until ``coverage`` of the voxels are covered,
    the next sphere would be smaller than ``min_radius``, or ``max_spheres`` are placed.
    Big spheres fill the inside, small ones the edges and corners, so the footprint and
    height reach the hull's walls; ``reach`` (in voxels) lets each sphere pass the hull's
    face by that much, trading a bulge of half a voxel for filling the scallops between
    spheres along flat walls.
    """
    v = hull.voxel
    occ = np.pad(hull.occ, 1)  # the grid's border is outside
    rad_grid = (ndimage.distance_transform_edt(occ) * v - v / 2 + reach * v)[1:-1, 1:-1, 1:-1]
    cells = np.argwhere(hull.occ)  # work on the occupied voxels only
    rad = rad_grid[tuple(cells.T)]
    slot = np.full(hull.occ.shape, -1, np.int64)
    slot[tuple(cells.T)] = np.arange(len(cells))
    uncovered = np.ones(len(cells), bool)
    total = left = len(cells)
    centres, radii = [], []
    shape = np.array(hull.occ.shape)
    while len(centres) < max_spheres and left > (1 - coverage) * total:
        cand = np.where(uncovered, rad, -1.0)
        i = int(np.argmax(cand))
        r = float(cand[i])
        if r < min_radius:
            break
        c = cells[i]
        k = int(np.ceil(r / v)) + 1
        a, b = np.maximum(c - k, 0), np.minimum(c + k + 1, shape)
        s = slot[a[0]:b[0], a[1]:b[1], a[2]:b[2]]
        g = np.indices(s.shape).reshape(3, -1).T + a
        inside = (np.sum(((g - c) * v) ** 2, axis=1) <= (r + v / 2) ** 2) & (s.ravel() >= 0)
        hit = s.ravel()[inside]
        left -= int(uncovered[hit].sum())
        uncovered[hit] = False
        centres.append(hull.origin + (c + 0.5) * v)
        radii.append(r)
    if not centres:
        raise CaptureError(f"pack_spheres: the hull is thinner than min_radius {min_radius}")
    return np.array(centres), np.array(radii)
