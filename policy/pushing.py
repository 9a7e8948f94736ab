"""Planar pushing: the block's outline, pose errors and a quasi-static push model.

The model is the classic one for a point pusher on a block resting on a table
with uniform pressure (Goyal et al.'s limit surface, ellipsoid approximation as
used by Lynch & Mason): a wrench F = (f, m) at the centre of mass moves the block
with twist V ~ (f, m / c^2), where c = m_max / f_max is the mean distance of the
support points from the centre of mass. A push sticks when the force needed to
move the contact point with the pusher lies inside the contact's friction cone,
and slides along the cone's edge otherwise. Everything works on batches of
candidate pushes with plain numpy arrays, so a planner can roll out hundreds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def wrap(a: np.ndarray | float) -> np.ndarray | float:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rot2(theta: np.ndarray | float) -> np.ndarray:
    """2-D rotation matrices (..., 2, 2) for angles ``theta``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


@dataclass(frozen=True)
class BlockShape:
    """A block's footprint as a union of axis-aligned rectangles in its body frame."""

    centers: np.ndarray  # (K, 2) rectangle centres
    halves: np.ndarray  # (K, 2) half sizes
    com: np.ndarray  # (2,) centre of mass in the body frame
    c: float  # limit-surface ratio m_max / f_max (m)

    @staticmethod
    def from_body(body) -> BlockShape:
        """Footprint of a scene body (``shape`` kind tblock or box) and its support."""
        kind = body.shape.get("kind") if body.shape else None
        if kind == "tblock":
            bx, by = body.shape["bar"]
            sx, sy = body.shape["stem"]
            centers = np.array([[0.0, by / 2], [0.0, -sy / 2]])
            halves = np.array([[bx / 2, by / 2], [sx / 2, sy / 2]])
        elif kind == "box":
            w, h = body.shape["size"]
            centers, halves = np.zeros((1, 2)), np.array([[w / 2, h / 2]])
        else:
            raise ValueError(f"body {body.name!r}: the pushing model needs a 'tblock' or 'box' "
                             f"shape, got {kind!r}")
        pts = np.asarray(body.spheres, np.float64)[:, :2]
        com = pts.mean(axis=0)
        c = float(np.mean(np.linalg.norm(pts - com, axis=1)))
        return BlockShape(centers, halves, com, max(c, 1e-3))

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (m) of body-frame points (..., 2) to the footprint."""
        p = np.asarray(p, np.float64)[..., None, :]
        d = np.abs(p - self.centers) - self.halves
        out = np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(-1), 0.0)
        return out.min(-1)

    def sdf_world(self, p: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Signed distance of world points (..., 2) to the block at ``pose`` (x, y, yaw)."""
        return self.sdf(to_body(p, pose))

    def outward(self, p: np.ndarray, eps: float = 1e-4) -> np.ndarray:
        """Unit gradient of the signed distance at body-frame points (..., 2)."""
        p = np.asarray(p, np.float64)
        g = np.stack([self.sdf(p + [eps, 0]) - self.sdf(p - [eps, 0]),
                      self.sdf(p + [0, eps]) - self.sdf(p - [0, eps])], -1)
        return g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)

    def corners(self) -> np.ndarray:
        """Corners of every rectangle (4K, 2): keypoints for pose distances."""
        s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)
        return (self.centers[:, None] + s[None] * self.halves[:, None]).reshape(-1, 2)

    def contacts(self, pusher_radius: float, spacing: float = 0.02, end_margin: float = 0.007,
                 clearance: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
        """Points on the outline a round pusher can touch: (points (P, 2), outward normals).

        Points closer than ``end_margin`` to an edge's end are left out (the pusher
        slips off convex corners), and so are points where a pusher ``clearance``
        off the edge would touch another part of the block (concave corners).
        """
        pts, nrm = [], []
        for cen, h in zip(self.centers, self.halves):
            for axis in (0, 1):
                for sign in (-1.0, 1.0):
                    other = 1 - axis
                    length = 2 * h[other] - 2 * end_margin
                    if length < 0:
                        continue
                    k = max(1, int(round(length / spacing)) + 1)
                    ts = np.linspace(-h[other] + end_margin, h[other] - end_margin, k)
                    for t in ts:
                        p = cen.copy()
                        p[axis] += sign * h[axis]
                        p[other] += t
                        n = np.zeros(2)
                        n[axis] = sign
                        pts.append(p)
                        nrm.append(n)
        p, n = np.array(pts), np.array(nrm)
        on_outline = np.abs(self.sdf(p)) < 1e-9
        r = pusher_radius + clearance
        fits = self.sdf(p + r * n) > r - 1e-6
        keep = on_outline & fits
        return p[keep], n[keep]


def to_body(p: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (..., 2) in the frame of a body at ``pose`` (x, y, yaw)."""
    R = rot2(pose[2])
    return (np.asarray(p, np.float64) - pose[:2]) @ R


def to_world(p: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Body-frame points (..., 2) of a body at ``pose`` in the world."""
    R = rot2(pose[2])
    return np.asarray(p, np.float64) @ R.T + pose[:2]


def pose_error(pose: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position error in m, |yaw error| in rad) of poses (..., 3) against ``goal``."""
    pose = np.asarray(pose, np.float64)
    dp = np.linalg.norm(pose[..., :2] - goal[:2], axis=-1)
    return dp, np.abs(wrap(pose[..., 2] - goal[2]))


def pose_cost(pose: np.ndarray, goal: np.ndarray, rho: float) -> np.ndarray:
    """Scalar distance sqrt(dp^2 + (rho * dyaw)^2) of poses (..., 3) to ``goal``."""
    dp, dy = pose_error(pose, goal)
    return np.sqrt(dp**2 + (rho * dy) ** 2)


@dataclass
class Rollout:
    """Predicted block poses of a batch of pushes at each pusher displacement checkpoint."""

    poses: np.ndarray  # (C, S, 3) body-origin poses after each checkpoint
    valid: np.ndarray  # (C, S) bool: the pusher still on its edge, the model still trusted


def simulate_pushes(shape: BlockShape, pose: np.ndarray, contact: np.ndarray, normal: np.ndarray,
                    direction: np.ndarray, length: float, step: float, mu: float,
                    checkpoints: np.ndarray,
                    span: tuple[np.ndarray, np.ndarray] | None = None) -> Rollout:
    """Roll the quasi-static model for C pushes of the block at ``pose`` (x, y, yaw).

    ``contact``/``normal`` (C, 2): body-frame contact points on the outline and
    their outward normals; ``direction`` (C, 2): unit world push directions. The
    pusher advances ``length`` in increments of ``step``; poses are returned at
    the displacements ``checkpoints`` (S,). ``span`` is :func:`edge_span` of the
    contacts (computed here when not given).
    """
    C = len(contact)
    n_steps = int(math.ceil(length / step))
    tan_mu = math.tan(math.atan(mu))
    x = np.tile(np.asarray(pose, np.float64), (C, 1))  # body origin poses
    r = np.asarray(contact, np.float64) - shape.com  # contact rel. COM, body frame
    n_in = -np.asarray(normal, np.float64)
    t_dir = np.stack([-n_in[:, 1], n_in[:, 0]], -1)  # edge tangent
    ok = np.ones(C, bool)
    c2 = shape.c**2
    # where each contact may slide along its edge before the pusher falls off
    lo, hi = span if span is not None else edge_span(shape, contact, normal)
    s_along = np.zeros(C)
    cps = np.asarray(checkpoints, np.float64)
    out = np.zeros((C, len(cps), 3))
    valid = np.zeros((C, len(cps)), bool)
    ci = 0
    travelled = 0.0
    com_w = x[:, :2] + np.einsum("cij,j->ci", rot2(x[:, 2]), shape.com)
    for _ in range(n_steps):
        ds = min(step, length - travelled)
        travelled += ds
        Rt = rot2(-x[:, 2])  # world -> body
        v = np.einsum("cij,cj->ci", Rt, direction) * ds  # pusher displacement, body frame
        u = np.stack([-r[:, 1], r[:, 0]], -1)
        # sticking: the force moving the contact point with the pusher, f = M^-1 v
        # with M = I + u u^T / c^2 (Sherman-Morrison inverse)
        uv = np.einsum("ci,ci->c", u, v)
        f = v - u * (uv / (c2 + np.einsum("ci,ci->c", u, u)))[:, None]
        fn = np.einsum("ci,ci->c", f, n_in)
        ft = np.einsum("ci,ci->c", f, t_dir)
        pushing = np.einsum("ci,ci->c", v, n_in) > 1e-12
        slide = np.abs(ft) > tan_mu * np.maximum(fn, 0.0) + 1e-15
        if slide.any():
            side = np.sign(ft)
            fe = n_in + (tan_mu * side)[:, None] * t_dir
            Mfe = fe + u * (np.einsum("ci,ci->c", u, fe) / c2)[:, None]
            scale = np.einsum("ci,ci->c", v, n_in) / np.maximum(
                np.einsum("ci,ci->c", Mfe, n_in), 1e-12)
            f = np.where(slide[:, None], fe * scale[:, None], f)
            # the contact point slides along the edge by the tangential mismatch
            Mf = f + u * (np.einsum("ci,ci->c", u, f) / c2)[:, None]
            slip = np.einsum("ci,ci->c", v - Mf, t_dir)
            s_along = s_along + np.where(slide, slip, 0.0)
            r = r + np.where(slide, slip, 0.0)[:, None] * t_dir
        f = np.where(pushing[:, None], f, 0.0)
        omega = np.einsum("ci,ci->c", u, f) / c2
        dcom = np.einsum("cij,cj->ci", rot2(x[:, 2]), f)
        com_w = com_w + dcom
        x[:, 2] = x[:, 2] + omega
        x[:, :2] = com_w - np.einsum("cij,j->ci", rot2(x[:, 2]), shape.com)
        ok &= (s_along > lo) & (s_along < hi)
        while ci < len(cps) and travelled >= cps[ci] - 1e-12:
            out[:, ci] = x
            valid[:, ci] = ok
            ci += 1
    while ci < len(cps):
        out[:, ci] = x
        valid[:, ci] = ok
        ci += 1
    return Rollout(out, valid)


def edge_span(shape: BlockShape, p: np.ndarray, n: np.ndarray, margin: float = 0.004
              ) -> tuple[np.ndarray, np.ndarray]:
    """How far each contact can slide along its edge (negative, positive) before leaving it."""
    p, n = np.asarray(p, np.float64), np.asarray(n, np.float64)
    t = np.stack([n[:, 1], -n[:, 0]], -1)
    lo, hi = np.zeros(len(p)), np.zeros(len(p))
    for k in range(len(p)):
        for sgn, outv in ((-1.0, lo), (1.0, hi)):
            s = 0.0
            while s < 0.3:
                q = p[k] + (s + 0.002) * sgn * t[k]
                if abs(shape.sdf(q)) > 1e-6 or shape.sdf(q + 0.003 * n[k]) < 0.0029:
                    break
                s += 0.002
            outv[k] = sgn * max(s - margin, 0.0)
    return lo, hi


def first_contact(starts: np.ndarray, dirs: np.ndarray, centers: np.ndarray,
                  reach: float | np.ndarray) -> np.ndarray:
    """Travel (C,) along ``dirs`` from ``starts`` (C, 2) until a disc of radius ``reach`` (one,
    or (K,) one per centre) about any of ``centers`` (C, K, 2) or (K, 2) is touched; inf where
    the line misses them all.

    With ``reach`` = pusher radius + sphere radius this is where a round pusher
    first meets a block made of spheres.
    """
    rel = np.asarray(centers, np.float64) - np.asarray(starts, np.float64)[:, None, :]
    b = np.einsum("cki,ci->ck", rel, dirs)  # along the line
    perp2 = np.einsum("cki,cki->ck", rel, rel) - b**2
    h2 = reach**2 - perp2
    s = b - np.sqrt(np.maximum(h2, 0.0))
    s = np.where((h2 >= 0.0) & (s >= 0.0), s, np.inf)  # discs missed or behind the start
    inside = np.einsum("cki,cki->ck", rel, rel) < reach**2
    return np.where(inside, 0.0, s).min(axis=1)
