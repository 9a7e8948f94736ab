"""Gaussians attached to the bodies of the twin's MuJoCo model, and posing them each tick.

Every Gaussian has a parent body (MuJoCo body index; 0 = world, i.e. static) and a
mean, orientation and scale in that body's frame. The table, each scene body and
each Franka link are sampled as layers of flat, nearly opaque disks on their
surfaces; their world means and quaternions follow the body poses that
``MujocoPhysics.link_poses()`` (or mujoco-warp's ``xpos``/``xquat``) report.

Parts are stored contiguously (static ones first) and named in ``parts`` so the
correction can pick, for example, only the Gaussians of bodies that take visual
forces.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import mujoco
import numpy as np
import warp as wp

# quat_mul / quat_rotate: the shared numpy versions, re-exported for this module's users
from realissim.protocol.poses import quat_mul as quat_mul
from realissim.protocol.poses import quat_rotate as quat_rotate

from ..physics.model import ModelIndex, panda_urdf
from ..scene import Scene, SceneError

# Panda links that carry a collision mesh (example-robot-data file names).
_LINK_MESHES = {f"panda_link{i}": f"link{i}.stl" for i in range(8)} | {"panda_hand": "hand.stl"}
_LINK_GREY = {"panda_link7": 0.35}  # the real arm's wrist flange is dark grey
PUSHER_COLOR = np.array([0.12, 0.12, 0.12])  # the scene's default robot.tool.color


@dataclass
class GaussianDensity:
    """Sampling density of each part: Gaussian spacing in metres, and the disk shape."""

    table_spacing: float = 0.03
    body_spacing: float = 0.006
    robot_spacing: float = 0.015
    sigma_ratio: float = 0.6  # disk standard deviation / spacing: neighbours overlap
    thin_ratio: float = 0.15  # disk thickness / disk standard deviation
    opacity: float = 0.98
    table_texture: float = 0.05  # +- relative brightness jitter of the table
    wall_shade: float = 0.8  # side walls' colour / top colour (walls catch less light)
    seed: int = 0

    def check(self) -> None:
        """Raise ValueError naming the first field out of range."""
        for name in ("table_spacing", "body_spacing", "robot_spacing", "sigma_ratio",
                     "thin_ratio", "opacity"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"GaussianDensity.{name}: must be > 0, got {v}")
        if self.opacity > 1:
            raise ValueError(f"GaussianDensity.opacity: must be <= 1, got {self.opacity}")
        if not 0 <= self.table_texture < 1:
            raise ValueError(f"GaussianDensity.table_texture: must be in [0, 1), "
                             f"got {self.table_texture}")


@dataclass
class SceneGaussians:
    """Gaussians in their parent bodies' frames (plain arrays, one row per Gaussian)."""

    body: np.ndarray  # (G,) int32 MuJoCo body index, 0 = world
    mean: np.ndarray  # (G, 3) in the body frame
    quat: np.ndarray  # (G, 4) (w, x, y, z) in the body frame
    scale: np.ndarray  # (G, 3) standard deviations along the Gaussian's axes
    opacity: np.ndarray  # (G,)
    color: np.ndarray  # (G, 3) RGB in [0, 1]
    parts: dict[str, slice] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.body)

    @property
    def static(self) -> np.ndarray:
        """Mask of Gaussians on the world body (never move)."""
        return self.body == 0

    def select(self, names: list[str]) -> np.ndarray:
        """Indices of the Gaussians of the named parts."""
        return np.concatenate([np.arange(len(self))[self.parts[n]] for n in names])

    def as_dict(self) -> dict[str, np.ndarray | list]:
        """Plain arrays for the wire or a recording (parts as [name, start, stop])."""
        return {"body": self.body, "mean": self.mean, "quat": self.quat, "scale": self.scale,
                "opacity": self.opacity, "color": self.color,
                "parts": [[k, s.start, s.stop] for k, s in self.parts.items()]}


# ---------------------------------------------------------------- appearance files
APPEARANCE_FORMAT = "realissim-appearance/1"
# the parts an appearance file may hold besides the scene's bodies, links and pusher;
# both are static (world frame): the table, and what the cameras see beyond it
WORLD_PARTS = ("table", "background")
_PART_FIELDS = {"mean": 3, "quat": 4, "scale": 3, "opacity": 0, "color": 3}


@dataclass
class PartAppearance:
    """Fitted Gaussians of one part, in its parent's frame (its body; the world for the
    table and the background); ``scale`` standard deviations, ``opacity`` and ``color`` in
    [0, 1]."""

    mean: np.ndarray  # (N, 3)
    quat: np.ndarray  # (N, 4) (w, x, y, z)
    scale: np.ndarray  # (N, 3)
    opacity: np.ndarray  # (N,)
    color: np.ndarray  # (N, 3)

    def __len__(self) -> int:
        return len(self.mean)


def save_appearance(parts: dict[str, PartAppearance], path) -> str:
    """Write an appearance file (npz: ``<part>/<field>`` arrays and the format tag)."""
    arrays: dict[str, np.ndarray] = {"format": np.array(APPEARANCE_FORMAT)}
    for name, a in parts.items():
        for f in _PART_FIELDS:
            arrays[f"{name}/{f}"] = np.asarray(getattr(a, f), np.float32)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path


def load_appearance(path) -> dict[str, PartAppearance]:
    """Read and check an appearance file; SceneError names the file and the bad entry."""
    where = f"appearance {os.fspath(path)!r}"
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise SceneError(f"{where}: no such file") from None
    except (OSError, ValueError, EOFError) as e:
        raise SceneError(f"{where}: not a readable npz file ({e})") from None
    fmt = str(data.pop("format", ""))
    if fmt != APPEARANCE_FORMAT:
        raise SceneError(f"{where}: format {fmt!r}, expected {APPEARANCE_FORMAT!r}")
    names = sorted({k.split("/", 1)[0] for k in data})
    parts = {}
    for name in names:
        got = {}
        for f in _PART_FIELDS:
            a = data.get(f"{name}/{f}")
            if a is None:
                raise SceneError(f"{where}: part {name!r} has no {f!r} array")
            got[f] = np.asarray(a, np.float64)
        n = len(got["mean"])
        for f, width in _PART_FIELDS.items():
            a = got[f]
            want = (n, width) if width else (n,)
            if a.shape != want or not np.isfinite(a).all():
                raise SceneError(f"{where}: {name}/{f} must be finite with shape {want}, got "
                                 f"{a.shape}")
        if n == 0 or (got["scale"] <= 0).any() or (np.linalg.norm(got["quat"], axis=1) < 1e-9
                                                   ).any():
            raise SceneError(f"{where}: part {name!r} needs Gaussians with scales > 0 and "
                             f"non-zero quaternions")
        if ((got["opacity"] < 0) | (got["opacity"] > 1)).any() or \
                ((got["color"] < 0) | (got["color"] > 1)).any():
            raise SceneError(f"{where}: part {name!r}: opacity and color must be in [0, 1]")
        got["quat"] = got["quat"] / np.linalg.norm(got["quat"], axis=1, keepdims=True)
        parts[name] = PartAppearance(**got)
    if not parts:
        raise SceneError(f"{where}: holds no parts")
    return parts


# ---------------------------------------------------------------- geometry helpers
def quat_z_to(n: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) turning +z onto the unit normals ``n`` (N, 3)."""
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    q = np.column_stack([1.0 + n[:, 2], -n[:, 1], n[:, 0], np.zeros(len(n))])
    flip = q[:, 0] < 1e-9  # n = -z: any half turn about a horizontal axis
    q[flip] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def read_stl(path: str) -> np.ndarray:
    """Triangles (T, 3, 3) of a binary or ASCII STL file."""
    with open(path, "rb") as f:
        data = f.read()
    if len(data) >= 84:
        n = int.from_bytes(data[80:84], "little")
        if len(data) == 84 + 50 * n:
            rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                                      ("a", "<u2")]), count=n, offset=84)
            return rec["v"].astype(np.float64)
    text = data.decode("ascii", errors="replace")
    verts = [list(map(float, ln.split()[1:4])) for ln in text.splitlines()
             if ln.strip().startswith("vertex")]
    if not verts or len(verts) % 3:
        raise ValueError(f"{path}: not a readable STL file")
    return np.array(verts).reshape(-1, 3, 3)


def sample_mesh(tris: np.ndarray, spacing: float, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray]:
    """Roughly even surface points (one per ``spacing`` cell) and their face normals."""
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    cr = np.cross(e1, e2)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    keep = area > 1e-12
    tris, cr, area = tris[keep], cr[keep], area[keep]
    n_draw = int(np.ceil(4.0 * area.sum() / spacing**2)) + 1
    t = rng.choice(len(tris), size=n_draw, p=area / area.sum())
    u, v = rng.random(n_draw), rng.random(n_draw)
    fold = u + v > 1
    u[fold], v[fold] = 1 - u[fold], 1 - v[fold]
    a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
    pts = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    nrm = cr[t] / np.linalg.norm(cr[t], axis=1, keepdims=True)
    # thin the random draw to one point per voxel: even coverage without clumps
    cell = np.floor(pts / spacing).astype(np.int64)
    _, first = np.unique(cell, axis=0, return_index=True)
    first.sort()
    return pts[first], nrm[first]


def _in_rects(p: np.ndarray, rects) -> np.ndarray:
    inside = np.zeros(len(p), dtype=bool)
    for x0, y0, x1, y1 in rects:
        inside |= (p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)
    return inside


def sample_prism(rects, height: float, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top face and side walls of a union of rectangles extruded to ``height``.

    Returns points, normals and a top-face mask; the bottom (on the table) is left out.
    """
    pts, nrm, top = [], [], []
    for x0, y0, x1, y1 in rects:
        nx, ny = max(1, round((x1 - x0) / spacing)), max(1, round((y1 - y0) / spacing))
        gx = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
        gy = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
        X, Y = np.meshgrid(gx, gy, indexing="ij")
        p = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, height)])
        pts.append(p)
        nrm.append(np.tile([0.0, 0.0, 1.0], (len(p), 1)))
        top.append(np.ones(len(p), dtype=bool))
    nz = max(1, round(height / spacing))
    zs = (np.arange(nz) + 0.5) * height / nz
    for x0, y0, x1, y1 in rects:
        for a, b, n in (((x0, y0), (x1, y0), (0, -1)), ((x1, y0), (x1, y1), (1, 0)),
                        ((x1, y1), (x0, y1), (0, 1)), ((x0, y1), (x0, y0), (-1, 0))):
            length = math.hypot(b[0] - a[0], b[1] - a[1])
            ne = max(1, round(length / spacing))
            s = (np.arange(ne) + 0.5) / ne
            e = np.column_stack([a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])])
            # an edge segment is a wall only where just outside it is outside the union
            probe = e + 1e-5 * np.array(n, dtype=float)
            e = e[~_in_rects(probe, rects)]
            if len(e) == 0:
                continue
            E = np.repeat(e, nz, axis=0)
            Z = np.tile(zs, len(e))
            pts.append(np.column_stack([E, Z]))
            nrm.append(np.tile([n[0], n[1], 0.0], (len(E), 1)))
            top.append(np.zeros(len(E), dtype=bool))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(top)


def sample_spheres(centers: np.ndarray, radius: float | np.ndarray, spacing: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Surface points of a union of spheres, one radius or one per sphere (Fibonacci lattice)."""
    centers = np.asarray(centers, np.float64)
    radii = np.broadcast_to(np.asarray(radius, np.float64), (len(centers),))
    pts, nrm = [], []
    for k, (c, rad) in enumerate(zip(centers, radii)):
        n = max(8, int(round(4 * math.pi * rad**2 / spacing**2)))
        i = np.arange(n) + 0.5
        phi = np.arccos(1 - 2 * i / n)
        th = math.pi * (1 + 5**0.5) * i
        unit = np.column_stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)])
        p = c + rad * unit
        d = np.linalg.norm(p[:, None, :] - centers[None, :, :], axis=2)
        # a point on sphere k is hidden when inside another sphere (closer than its radius)
        other = np.arange(len(centers)) != k
        other &= np.linalg.norm(centers - c, axis=1) >= 1e-12
        exposed = (d[:, other] >= radii[other] * 0.999).all(axis=1)
        pts.append(p[exposed])
        nrm.append(unit[exposed])
    return np.concatenate(pts), np.concatenate(nrm)


def sample_cylinder(radius: float, z0: float, z1: float, spacing: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Side wall and the z1 end cap (the pusher's tip) of a cylinder along z from z0 to z1."""
    na = max(6, round(2 * math.pi * radius / spacing))
    nz = max(1, round((z1 - z0) / spacing))
    a = 2 * math.pi * (np.arange(na) + 0.5) / na
    z = z0 + (np.arange(nz) + 0.5) * (z1 - z0) / nz
    A, Z = np.meshgrid(a, z, indexing="ij")
    side_n = np.column_stack([np.cos(A.ravel()), np.sin(A.ravel()), np.zeros(A.size)])
    side = np.column_stack([radius * side_n[:, :2], Z.ravel()])
    # the cap in rings
    cap, cap_n = [np.array([[0.0, 0.0, z1]])], [np.array([[0.0, 0.0, 1.0]])]
    nr = max(1, round(radius / spacing))
    for k in range(1, nr + 1):
        r = radius * k / (nr + 0.5)
        m = max(6, round(2 * math.pi * r / spacing))
        b = 2 * math.pi * np.arange(m) / m
        cap.append(np.column_stack([r * np.cos(b), r * np.sin(b), np.full(m, z1)]))
        cap_n.append(np.tile([0.0, 0.0, 1.0], (m, 1)))
    return np.concatenate([side, *cap]), np.concatenate([side_n, *cap_n])


# ---------------------------------------------------------------- scene builder
class _Builder:
    def __init__(self, dens: GaussianDensity):
        self.d = dens
        self.fitted: dict[str, PartAppearance] = {}  # parts that replace the sampled ones
        self.rows: list[tuple] = []
        self.parts: dict[str, slice] = {}
        self.n = 0

    def add(self, name: str, body: int, pts: np.ndarray, nrm: np.ndarray, spacing: float,
            color: np.ndarray) -> None:
        if name in self.fitted:
            self.add_fitted(name, body, self.fitted[name])
            return
        g = len(pts)
        if g == 0:
            return
        sig = self.d.sigma_ratio * spacing
        scale = np.tile([sig, sig, sig * self.d.thin_ratio], (g, 1))
        col = np.broadcast_to(np.asarray(color, dtype=np.float64), (g, 3))
        self.rows.append((np.full(g, body), pts, quat_z_to(nrm), scale,
                          np.full(g, self.d.opacity), np.clip(col, 0.0, 1.0)))
        self.parts[name] = slice(self.n, self.n + g)
        self.n += g

    def add_fitted(self, name: str, body: int, a: PartAppearance) -> None:
        g = len(a)
        self.rows.append((np.full(g, body), a.mean, a.quat, a.scale, a.opacity, a.color))
        self.parts[name] = slice(self.n, self.n + g)
        self.n += g

    def done(self) -> SceneGaussians:
        cols = [np.concatenate([r[i] for r in self.rows]) for i in range(6)]
        return SceneGaussians(body=cols[0].astype(np.int32), mean=cols[1], quat=cols[2],
                              scale=cols[3], opacity=cols[4], color=cols[5],
                              parts=dict(self.parts))


def build_scene_gaussians(scene: Scene, model: mujoco.MjModel, idx: ModelIndex,
                          density: GaussianDensity | None = None) -> SceneGaussians:
    """Gaussians of the table, every scene body, the Franka links and the pusher; a part
    the scene's appearance file holds (and its ``background``) comes from the file instead."""
    dens = density or GaussianDensity()
    dens.check()
    rng = np.random.default_rng(dens.seed)
    out = _Builder(dens)
    fitted = load_appearance(scene.appearance) if scene.appearance else {}
    known = set(WORLD_PARTS) | set(_LINK_MESHES) | {"pusher"} | {b.name for b in scene.bodies}
    unknown = sorted(set(fitted) - known)
    if unknown:
        raise SceneError(f"appearance {scene.appearance!r}: parts {unknown} are not in this "
                         f"scene (its parts: {sorted(known)})")
    # a fitted part is still sampled first, so the random stream (every other part) is
    # the procedural one
    out.fitted = fitted

    # table: the ground plane patch (MuJoCo plane size = half extents), just below z
    gr = scene.ground
    sp = dens.table_spacing
    nx, ny = max(1, round(2 * gr.size[0] / sp)), max(1, round(2 * gr.size[1] / sp))
    gx = gr.center[0] - gr.size[0] + (np.arange(nx) + 0.5) * 2 * gr.size[0] / nx
    gy = gr.center[1] - gr.size[1] + (np.arange(ny) + 0.5) * 2 * gr.size[1] / ny
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, gr.z - 0.002)])
    shade = 1.0 + dens.table_texture * rng.uniform(-1, 1, len(pts))
    out.add("table", 0, pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), sp,
            gr.color[None, :] * shade[:, None])
    if "background" in fitted:
        out.add_fitted("background", 0, fitted["background"])

    # robot links from the collision meshes, in each link's own frame
    mesh_dir = os.path.join(os.path.dirname(panda_urdf()), "..", "meshes", "collision")
    for link, fname in _LINK_MESHES.items():
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, link)
        if bid < 0:
            continue
        path = os.path.join(mesh_dir, fname)
        if not os.path.exists(path):
            raise FileNotFoundError(f"Panda collision mesh {path} is missing")
        p, n = sample_mesh(read_stl(path), dens.robot_spacing, rng)
        grey = _LINK_GREY.get(link)
        color = scene.robot.color if grey is None else np.full(3, grey)
        color = scene.robot.link_colors.get(link, color)
        out.add(link, bid, p, n, dens.robot_spacing, color)
    tool = scene.robot.tool
    tool_bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, tool.link)
    p, n = sample_cylinder(tool.radius, tool.offset, tool.offset + tool.length,
                           dens.body_spacing)
    out.add("pusher", tool_bid, p, n, dens.body_spacing, tool.color)

    # scene bodies: shaped ones as prisms (top + walls), others as their sphere union
    for b, bid in zip(scene.bodies, idx.body_ids):
        rects = b.footprint()
        if rects:
            p, n, top = sample_prism(rects, b.height, dens.body_spacing)
            color = np.where(top[:, None], b.color[None, :], dens.wall_shade * b.color[None, :])
        else:
            p, n = sample_spheres(b.spheres, b.radii, dens.body_spacing)
            color = b.color
        out.add(b.name, int(bid), p, n, dens.body_spacing, color)
    return out.done()


# ---------------------------------------------------------------- posing
def world_gaussians(g: SceneGaussians, body_pos: np.ndarray, body_quat: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """World means (..., G, 3) and quaternions (..., G, 4) for body poses (..., nbody, 3|4)."""
    body_pos, body_quat = np.asarray(body_pos), np.asarray(body_quat)
    if body_pos.shape[-1] != 3 or body_quat.shape[-1] != 4 or \
            body_pos.shape[:-1] != body_quat.shape[:-1]:
        raise ValueError(f"body_pos (..., nbody, 3) and body_quat (..., nbody, 4) disagree: "
                         f"{body_pos.shape}, {body_quat.shape}")
    if len(g) and g.body.max() >= body_pos.shape[-2]:
        raise ValueError(f"body_pos: {body_pos.shape[-2]} bodies, Gaussians refer to body "
                         f"{int(g.body.max())}")
    p = body_pos[..., g.body, :]
    q = body_quat[..., g.body, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return p + quat_rotate(q, g.mean), quat_mul(q, g.quat)


@wp.func
def _qmul_wxyz(a: wp.vec4, b: wp.vec4) -> wp.vec4:
    return wp.vec4(a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                   a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                   a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                   a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0])


@wp.kernel
def pose_gaussians_kernel(
    body: wp.array(dtype=int),
    mean_local: wp.array(dtype=wp.vec3),
    quat_local: wp.array(dtype=wp.vec4),
    body_pos: wp.array2d(dtype=wp.vec3),
    body_quat: wp.array2d(dtype=wp.quat),  # MuJoCo order: q[0] = w (as mujoco-warp stores it)
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
):
    """World pose of Gaussian i in world w; outputs are laid out world-major (w * G + i)."""
    w, i = wp.tid()
    b = body[i]
    qb = body_quat[w, b]
    qv = wp.vec4(qb[0], qb[1], qb[2], qb[3])
    qv = qv / wp.length(qv)
    u = wp.vec3(qv[1], qv[2], qv[3])
    v = mean_local[i]
    t = 2.0 * wp.cross(u, v)
    out = body_pos[w, b] + v + qv[0] * t + wp.cross(u, t)
    k = w * mean_local.shape[0] + i
    means[k] = out
    quats[k] = _qmul_wxyz(qv, quat_local[i])


class GaussianPoser:
    """Device copies of a SceneGaussians and the buffers its posed copies live in, N worlds.

    ``means``/``quats`` (N*G) are rewritten by :meth:`update`; ``scales``, ``opacities``
    and ``colors`` are tiled once; ``world_offsets`` splits them per world for the
    rasterizer.
    """

    def __init__(self, g: SceneGaussians, nworld: int = 1, device=None):
        if nworld < 1:
            raise ValueError(f"nworld: must be >= 1, got {nworld}")
        wp.init()
        self.device = wp.get_device(device)
        self.G, self.nworld = len(g), nworld
        self.nbody_min = int(g.body.max()) + 1
        d = self.device
        self.body = wp.array(g.body.astype(np.int32), dtype=int, device=d)
        self.mean_local = wp.array(g.mean.astype(np.float32), dtype=wp.vec3, device=d)
        self.quat_local = wp.array(g.quat.astype(np.float32), dtype=wp.vec4, device=d)
        self.means = wp.zeros(nworld * self.G, dtype=wp.vec3, device=d)
        self.quats = wp.zeros(nworld * self.G, dtype=wp.vec4, device=d)
        tile = lambda a: np.ascontiguousarray(np.tile(a.astype(np.float32), (nworld,) +  # noqa: E731
                                                      (1,) * (a.ndim - 1)))
        self.scales = wp.array(tile(g.scale), dtype=wp.vec3, device=d)
        self.opacities = wp.array(tile(g.opacity), dtype=float, device=d)
        self.colors = wp.array(tile(g.color), dtype=wp.vec3, device=d)
        self.world_offsets = np.arange(nworld + 1, dtype=np.int64) * self.G

    def update(self, body_pos, body_quat) -> tuple[wp.array, wp.array]:
        """Pose every world from body poses: wp.array2d (N, nbody) of vec3 / quat (w first),
        or numpy (N, nbody, 3) / (N, nbody, 4)."""
        if not isinstance(body_pos, wp.array):
            body_pos = wp.array(np.asarray(body_pos, np.float32).reshape(self.nworld, -1, 3),
                                dtype=wp.vec3, device=self.device)
        if not isinstance(body_quat, wp.array):
            body_quat = wp.array(np.asarray(body_quat, np.float32).reshape(self.nworld, -1, 4),
                                 dtype=wp.quat, device=self.device)
        if body_pos.shape[0] != self.nworld or body_quat.shape[0] != self.nworld:
            raise ValueError(f"body poses: need {self.nworld} worlds, got {body_pos.shape}")
        if min(body_pos.shape[1], body_quat.shape[1]) < self.nbody_min:
            raise ValueError(f"body poses: need at least {self.nbody_min} bodies, got "
                             f"{body_pos.shape[1]}")
        wp.launch(pose_gaussians_kernel, dim=(self.nworld, self.G), device=self.device,
                  inputs=[self.body, self.mean_local, self.quat_local, body_pos, body_quat],
                  outputs=[self.means, self.quats])
        return self.means, self.quats
