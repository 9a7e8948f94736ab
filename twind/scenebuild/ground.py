"""The ground plane: fitted robustly (RANSAC) to the views' depth points, or taken from
the calibration, with its extent from what the views see of it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .capture import Capture, CaptureError


@dataclass
class Ground:
    """A plane ``normal . x = offset`` (normal up, unit) and the rectangle the views saw."""

    normal: np.ndarray  # (3,)
    offset: float
    center: np.ndarray  # (2,) x, y of the seen extent's centre
    half_size: np.ndarray  # (2,) half extents in x and y
    inliers: int = 0

    @property
    def z(self) -> float:
        """Height of the plane at ``center``."""
        n = self.normal
        return float((self.offset - n[0] * self.center[0] - n[1] * self.center[1]) / n[2])

    @property
    def tilt_deg(self) -> float:
        """Angle between the plane's normal and world +z."""
        return math.degrees(math.acos(min(1.0, abs(float(self.normal[2])))))

    def height(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of world points above the plane."""
        return pts @ self.normal - self.offset


def fit_plane_ransac(pts: np.ndarray, threshold: float = 0.002, iterations: int = 300,
                     seed: int = 0) -> tuple[np.ndarray, float, np.ndarray]:
    """(unit normal, offset, inlier mask) of the plane most points lie within ``threshold`` of,
    refined by least squares on its inliers."""
    pts = np.asarray(pts, np.float64)
    if len(pts) < 3:
        raise CaptureError(f"ground: need at least 3 depth points, got {len(pts)}")
    rng = np.random.default_rng(seed)
    best, best_n = None, -1
    for _ in range(iterations):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        inl = np.abs(pts @ n - n @ a) < threshold
        k = int(inl.sum())
        if k > best_n:
            best, best_n = inl, k
    if best is None:
        raise CaptureError("ground: the depth points are degenerate (all on a line)")
    for _ in range(3):  # least squares on the inliers, then re-select with the refined plane
        q = pts[best]
        c = q.mean(axis=0)
        n = np.linalg.svd(q - c, full_matrices=False)[2][-1]
        best = np.abs((pts - c) @ n) < threshold
    return n, float(n @ c), best


def _up(n: np.ndarray, d: float, capture: Capture) -> tuple[np.ndarray, float]:
    # the cameras look down on the table: its normal points to their side
    eye = np.mean([v.T_world_cam[:3, 3] for v in capture.views], axis=0)
    return (n, d) if eye @ n - d > 0 else (-n, -d)


def _extent(pts: np.ndarray, q: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.percentile(pts[:, :2], [q, 100 - q], axis=0)
    return (lo + hi) / 2, (hi - lo) / 2


def fit_ground(capture: Capture, threshold: float = 0.002, seed: int = 0,
               max_points: int = 40000) -> Ground:
    """The table plane from every view's depth (object masks left out): RANSAC, then the
    extent of its inliers."""
    if not capture.has_depth:
        raise CaptureError("ground: fitting needs depth in every view (else use "
                           "ground_from_calibration)")
    pts = []
    for v in capture.views:
        objects = np.zeros(v.rgb.shape[:2], bool)
        for m in v.masks.values():
            objects |= m
        pts.append(v.points_world(~objects))
    p = np.concatenate(pts)
    rng = np.random.default_rng(seed)
    if len(p) > max_points:
        p = p[rng.choice(len(p), max_points, replace=False)]
    n, d, inl = fit_plane_ransac(p, threshold, seed=seed)
    n, d = _up(n, d, capture)
    c, h = _extent(p[inl])
    return Ground(n, d, c, h, int(inl.sum()))


def ground_from_calibration(capture: Capture, z: float = 0.0) -> Ground:
    """The plane z = ``z`` of the calibration's world frame, its extent where the views'
    image corners' rays meet it."""
    hits = []
    for v in capture.views:
        w, h = v.size
        uv = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [w / 2, h / 2]], float)
        o, d = v.rays_world(uv)
        down = d[:, 2] < -1e-6
        t = (z - o[2]) / d[down, 2]
        hits.append(o + t[:, None] * d[down])
    p = np.concatenate(hits)
    if len(p) == 0:
        raise CaptureError("ground: no view looks down at the plane")
    lo, hi = p[:, :2].min(axis=0), p[:, :2].max(axis=0)
    return Ground(np.array([0.0, 0.0, 1.0]), float(z), (lo + hi) / 2, (hi - lo) / 2)
