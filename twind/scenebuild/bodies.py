"""A carved, sphere-filled hull as a scene-file body: its frame, mass, centre of mass."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .capture import Capture
from .ground import Ground
from .hull import VoxelHull


@dataclass
class BuiltBody:
    """A body built from views: spheres (body frame), its world pose, mass and com."""

    name: str
    spheres: np.ndarray  # (K, 3) body frame
    radii: np.ndarray  # (K,)
    pos: np.ndarray  # (3,) world position of the body frame
    R: np.ndarray  # (3, 3) body-to-world rotation
    com: np.ndarray  # (3,) body frame: the hull's centroid
    mass: float
    color: np.ndarray  # (3,) mean colour of the masked pixels
    planar: bool

    @property
    def yaw(self) -> float:
        """Heading of the body's x axis about world z (rad)."""
        return math.atan2(self.R[1, 0], self.R[0, 0])

    def entry(self, friction: float = 0.5, digits: int = 5) -> dict:
        """The scene-file body entry (``twind/scene.py``'s schema) of this body."""
        sph = np.column_stack([self.spheres, self.radii]).round(digits).tolist()
        if self.planar:
            init = {"pos": self.pos.round(digits).tolist(),
                    "yaw_deg": round(math.degrees(self.yaw), 3)}
        else:
            init = {"pos": self.pos.round(digits).tolist(),
                    "quat": _quat(self.R).round(7).tolist()}
        return {"name": self.name, "spheres": sph, "com": self.com.round(digits).tolist(),
                "mass": round(float(self.mass), 6), "friction": friction,
                "color": self.color.round(3).tolist(), "visual_forces": True,
                "correction_dofs": "planar" if self.planar else "full", "init_pose": init}


def principal_frame(pts: np.ndarray, planar: bool) -> np.ndarray:
    """Body-to-world rotation (3, 3) of a point cloud's principal axes, major axis first.

    Planar: a yaw only (x, y in the ground plane, z up). Each axis points to where the
    points' third moment is positive (a T's stem, say); where that is zero by symmetry
    the axis follows from the other by right-handedness, so equal shapes get equal frames.
    """
    q = pts - pts.mean(axis=0)
    dims = 2 if planar else 3
    w, V = np.linalg.eigh(np.cov(q[:, :dims].T))
    V = V[:, ::-1]  # major axis first
    proj = q[:, :dims] @ V
    skew = np.mean(proj**3, axis=0) / np.maximum(np.std(proj, axis=0), 1e-12) ** 3
    if planar:
        x, y = V[:, 0], V[:, 1]
        if abs(skew[0]) >= abs(skew[1]):
            x = x * np.sign(skew[0] or 1.0)
            y = np.array([-x[1], x[0]])
        else:
            y = y * np.sign(skew[1] or 1.0)
            x = np.array([y[1], -y[0]])
        R = np.eye(3)
        R[:2, 0], R[:2, 1] = x, y
        return R
    order = np.argsort(-np.abs(skew))
    R = V * np.sign(np.where(skew == 0, 1.0, skew))
    a, b = order[0], order[1]  # keep the two best-determined axes, derive the third
    c = 3 - a - b
    R[:, c] = np.cross(R[:, (c + 1) % 3], R[:, (c + 2) % 3])
    return R


def _quat(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).ravel())
    return q


def mean_color(capture: Capture, name: str) -> np.ndarray:
    """Mean RGB in [0, 1] of the object's masked pixels over all views."""
    px = [v.rgb[v.masks[name]] for v in capture.views if name in v.masks]
    px = np.concatenate(px) if px else np.zeros((0, 3))
    return px.mean(axis=0) / 255.0 if len(px) else np.array([0.8, 0.3, 0.2])


def build_body(name: str, hull: VoxelHull, centres: np.ndarray, radii: np.ndarray,
               ground: Ground, density: float, color: np.ndarray, planar: bool = True
               ) -> BuiltBody:
    """The body of a hull and its spheres (world): frame at the hull's centroid and its
    principal axes (planar: on the ground, a yaw), com at the centroid, mass = density x
    hull volume."""
    if density <= 0:
        raise ValueError(f"density: must be > 0, got {density}")
    pts = hull.centres()
    c = pts.mean(axis=0)
    R = principal_frame(pts, planar)
    pos = c.copy()
    if planar:  # resting bodies keep their origin on the table, as the shipped scenes do
        pos[2] = ground.z
    to_body = lambda p: (p - pos) @ R  # noqa: E731 - world -> body frame
    return BuiltBody(name, to_body(centres), np.asarray(radii, float), pos, R, to_body(c),
                     float(density * hull.volume), np.clip(color, 0, 1), planar)


def world_spheres(body: BuiltBody) -> np.ndarray:
    """World centres (K, 3) of a built body's spheres at its pose."""
    return body.spheres @ body.R.T + body.pos
