"""Scene files: YAML parsed into typed, validated dataclasses.

Every error names the offending field (``bodies[0].mass: must be > 0``). A scene
is found by path, or by name among the shipped scenes (``--scene pusht.yaml``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np
import yaml

from realissim.protocol.limits import DOF, Q_MAX, Q_MIN

# quat_from_yaw / yaw_from_quat are re-exported: scene users have always imported them from here
from realissim.protocol.poses import quat_from_yaw as quat_from_yaw
from realissim.protocol.poses import quat_normalize
from realissim.protocol.poses import yaw_from_quat as yaw_from_quat
from realissim.protocol.strict import Fields, yaml_error


class SceneError(ValueError):
    """A scene file that cannot be used; the message names the bad field."""


# ---------------------------------------------------------------- helpers
def _fields(d: Any, path: str) -> Fields:
    """A strict reader of one scene mapping whose errors are SceneErrors naming the path."""
    return Fields(d, path, SceneError, root="scene")


@dataclass
class Pose:
    """Position and orientation (w, x, y, z) in the world frame."""

    pos: np.ndarray
    quat: np.ndarray

    @staticmethod
    def read(r: Fields) -> Pose:
        pos = r.vec("pos", 3)
        if r.has("quat") and r.has("yaw_deg"):
            raise SceneError(f"{r.path}: give either 'quat' or 'yaw_deg', not both")
        if r.has("quat"):
            q = r.vec("quat", 4)
            try:
                q = quat_normalize(q, 1e-9)
            except ValueError:
                raise SceneError(f"{r.path}.quat: zero quaternion") from None
        else:
            q = quat_from_yaw(math.radians(r.num("yaw_deg", 0.0)))
        r.done()
        return Pose(pos, q)


# ---------------------------------------------------------------- sections
@dataclass
class PhysicsConfig:
    """Tick rate and integrator settings."""

    rate: float = 60.0
    substeps: int = 8
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.81]))
    integrator: str = "implicitfast"
    cone: str = "elliptic"
    iterations: int = 50

    @property
    def dt(self) -> float:
        return 1.0 / (self.rate * self.substeps)


@dataclass
class GroundConfig:
    """The table top: a plane at height ``z`` with its friction.

    ``size`` is the half extent in x and y (MuJoCo's plane size) around ``center`` (x, y):
    a real table need not be centred on the robot base.
    """

    z: float = 0.0
    friction: float = 0.5
    color: np.ndarray = field(default_factory=lambda: np.array([0.62, 0.58, 0.52]))
    size: np.ndarray = field(default_factory=lambda: np.array([1.2, 1.2]))
    center: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass
class BodyConfig:
    """A rigid free body built from spheres (body frame), one radius or one per sphere."""

    name: str
    spheres: np.ndarray  # (K, 3) centres in the body frame
    radius: float  # the largest sphere radius (the one radius of fixed-radius bodies)
    mass: float
    friction: float
    init: Pose
    goal: Pose | None
    color: np.ndarray
    visual_forces: bool = True
    correction_dofs: str = "planar"  # "planar" (x, y, yaw: resting on the table) or "full"
    shape: dict = field(default_factory=dict)  # generator parameters, kept for renderers
    radii: np.ndarray | None = None  # (K,) per-sphere radii; None: all equal ``radius``
    explicit_com: np.ndarray | None = None  # (3,) body-frame centre of mass, if given
    # what collides: "spheres" (the paper's fixed-radius spheres) or "shape" (the shape's
    # boxes, flat-walled like the prism the renderer draws)
    collision: str = "spheres"

    def __post_init__(self) -> None:
        if self.radii is None:
            self.radii = np.full(len(self.spheres), float(self.radius))

    @property
    def height(self) -> float:
        """Top of the body above its origin (its spheres' top)."""
        return float((self.spheres[:, 2] + self.radii).max())

    def footprint(self) -> list[tuple[float, float, float, float]]:
        """A shaped body's footprint as rectangles (x0, y0, x1, y1), body frame ([] unshaped)."""
        s = self.shape
        if s.get("kind") == "tblock":
            (bw, bh), (sw, sh) = s["bar"], s["stem"]
            return [(-bw / 2, 0.0, bw / 2, bh), (-sw / 2, -sh, sw / 2, 0.0)]
        if s.get("kind") == "box":
            sx, sy = s["size"]
            return [(-sx / 2, -sy / 2, sx / 2, sy / 2)]
        return []

    @property
    def com(self) -> np.ndarray:
        """Centre of mass in the body frame: the explicit one, else the sphere centres' mean."""
        if self.explicit_com is not None:
            return self.explicit_com
        return self.spheres.mean(axis=0)


@dataclass
class ToolConfig:
    """A cylindrical pusher rigidly attached to a robot link (along the link's z axis)."""

    link: str = "panda_hand"
    radius: float = 0.012
    length: float = 0.10
    offset: float = 0.0  # start of the cylinder along the link's z axis
    mass: float = 0.1
    friction: float = 0.3
    color: np.ndarray = field(default_factory=lambda: np.array([0.12, 0.12, 0.12]))

    @property
    def tip_offset(self) -> float:
        return self.offset + self.length


@dataclass
class RobotConfig:
    """The Franka Panda and its joint position drives."""

    model: str = "panda"
    base: Pose = field(default_factory=lambda: Pose(np.zeros(3), np.array([1.0, 0, 0, 0])))
    q_init: np.ndarray = field(default_factory=lambda: np.zeros(DOF))
    kp: np.ndarray = field(default_factory=lambda: np.full(DOF, 2000.0))
    kv: np.ndarray = field(default_factory=lambda: np.full(DOF, 200.0))
    armature: float = 0.1
    gravcomp: bool = True
    tool: ToolConfig = field(default_factory=ToolConfig)
    color: np.ndarray = field(default_factory=lambda: np.array([0.92, 0.92, 0.92]))
    link_colors: dict[str, np.ndarray] = field(default_factory=dict)  # per link, over ``color``


@dataclass
class CameraConfig:
    """A pinhole camera; ``T`` is camera-to-world (or camera-to-link when attached)."""

    name: str
    real: bool
    width: int
    height: int
    K: np.ndarray
    T: np.ndarray  # (4, 4) OpenCV convention: x right, y down, z forward
    attach: str = ""  # robot link name for a robot-mounted camera
    rate: float = 10.0  # render publish rate (virtual cameras)


@dataclass
class CameraMask:
    """Pixels of one real camera the correction leaves out (people, cables, screens...).

    ``ignore``: rectangles (u0, v0, u1, v1) as fractions of the image width and height,
    so they survive resizing; ``image``: a mask file (white = compare, black = ignore),
    resized to the camera's size.
    """

    ignore: list[tuple[float, float, float, float]] = field(default_factory=list)
    image: str | None = None


@dataclass
class CorrectionConfig:
    """Visual-force correction settings (used in online mode).

    Gains are accelerations: force = mass * (kp * dp + ki * integral - kd * v), and
    torque = inertia * (kp * dtheta + ki * integral - kd * omega), so one set of
    gains suits light and heavy bodies. ``lr_*`` are Adam step sizes of the visual
    pose estimate per iteration (m, rad).
    """

    iterations: int = 3
    lr_pos: float = 0.0015
    lr_rot: float = 0.01
    kp_force: float = 600.0
    ki_force: float = 1500.0
    kd_force: float = 40.0
    kp_torque: float = 600.0
    ki_torque: float = 1500.0
    kd_torque: float = 40.0
    integral_limit: float = 0.01
    loss: str = "l1"
    max_force: float = 20.0
    max_torque: float = 1.0
    stale_s: float = 0.5
    masks: dict[str, CameraMask] = field(default_factory=dict)  # by real camera name
    # online refinement of the static layer's colours: per new frame, each pixel the
    # corrected bodies do not cover moves this fraction of the way to the (exposure-
    # compensated) camera image; 0 (the default) keeps the modelled colours
    appearance_rate: float = 0.0
    # the real arm lags the twin's (it follows it): the correction draws the arm at the
    # follower's measured joints (robot/measured) while those are at most this many
    # seconds of twin time behind, else at the twin's; 0: always at the twin's
    measured_arm_s: float = 0.25
    # pixels within this fraction of the image width of the drawn arm are not compared:
    # the arm's model (shape, colour, pose) never matches the real one exactly, and at
    # its silhouette that mismatch pulls the estimate of a body beside it. Off (0) by
    # default: it also hides the block's edge where the pusher touches it (bench/RESULTS.md)
    robot_margin: float = 0.0
    # the refinement launched at one tick is read at the next, so the device work runs
    # beside the host's physics and publishing instead of inside the tick: a new frame
    # acts one tick later. For fast ticks on the GPU (bench/RESULTS.md); off by default
    pipelined: bool = False


@dataclass
class Scene:
    """A whole validated scene; built once, never changed by the tick."""

    name: str
    physics: PhysicsConfig
    ground: GroundConfig
    bodies: list[BodyConfig]
    robot: RobotConfig
    cameras: list[CameraConfig]
    correction: CorrectionConfig
    source: str = ""  # YAML text, kept so recordings can store the scene
    path: str = ""
    # fitted Gaussians (twind scene appearance) replacing the procedural ones of the parts
    # the file holds; "" = all procedural
    appearance: str = ""
    appearance_digest: str = ""  # sha256 of the appearance file's bytes, read at load
    # the text the identity is taken from when it is not ``source``: a scene whose real
    # cameras were resized (``with_real_camera_size``) keeps its file's identity
    identity_source: str = ""

    @property
    def hash(self) -> str:
        """The scene's identity: its file's text, and the appearance file's content when it has
        one (renders, so image policies, depend on it; scenes without one keep their hash).
        A scene whose real cameras ``with_real_camera_size`` resized keeps its file's hash:
        policies, demos and saved states of the file stay valid on it."""
        text = (self.identity_source or self.source) + (
            f"\nappearance-sha256: {self.appearance_digest}" if self.appearance_digest else "")
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def body(self, name: str) -> BodyConfig:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(name)

    def camera(self, name: str) -> CameraConfig:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)


# ---------------------------------------------------------------- generators
def tblock_spheres(bar: tuple[float, float], stem: tuple[float, float], radius: float,
                   height: float | None = None) -> np.ndarray:
    """Sphere centres filling a T (bar on top along x, stem below along -y).

    The body origin is the top-centre of the bar's lower edge, as in the PushT
    task; the lowest spheres sit at z = radius so the block rests on its origin
    plane. ``height`` (default ``2 * radius``: one layer) stacks layers evenly so
    that the top spheres reach it.
    """
    d = 2 * radius
    pts = []
    nbx, nby = max(1, round(bar[0] / d)), max(1, round(bar[1] / d))
    for i in range(nbx):
        for j in range(nby):
            pts.append((-bar[0] / 2 + (i + 0.5) * bar[0] / nbx, (j + 0.5) * bar[1] / nby))
    nsx, nsy = max(1, round(stem[0] / d)), max(1, round(stem[1] / d))
    for i in range(nsx):
        for j in range(nsy):
            pts.append((-stem[0] / 2 + (i + 0.5) * stem[0] / nsx, -(j + 0.5) * stem[1] / nsy))
    return _stack(np.array(pts), radius, height)


def _stack(xy: np.ndarray, radius: float, height: float | None) -> np.ndarray:
    """Layers of the (N, 2) footprint centres from z = radius up to z = height - radius,
    no farther apart than one diameter (one layer when height is the diameter)."""
    d = 2 * radius
    height = d if height is None else float(height)
    nz = max(1, math.ceil((height - d) / d - 1e-9) + 1)
    zs = np.linspace(radius, height - radius, nz) if nz > 1 else np.array([radius])
    return np.concatenate([np.column_stack([xy, np.full(len(xy), z)]) for z in zs])


def _radius_and_spheres(r: Fields, base_dir: Path) -> tuple[float | None, np.ndarray,
                                                             np.ndarray | None]:
    """(one radius or None, centres (K, 3), per-sphere radii (K,) or None) of an explicit list."""
    if r.has("spheres"):
        try:
            raw = np.asarray(r.raw("spheres"), dtype=np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{r.path}.spheres: must be a list of [x, y, z] or [x, y, z, r]"
                             ) from None
        if raw.ndim != 2 or raw.shape[1] not in (3, 4) or len(raw) == 0:
            raise SceneError(f"{r.path}.spheres: must be a non-empty list of [x, y, z] or "
                             "[x, y, z, r]")
        where = f"{r.path}.spheres"
    else:
        fname = r.str("spheres_file")
        p = (base_dir / fname) if not Path(fname).is_absolute() else Path(fname)
        if not p.exists():
            raise SceneError(f"{r.path}.spheres_file: {p} does not exist")
        if p.suffix == ".npz":
            z = np.load(p)
            raw = z["centers"]
            if "radii" in z and raw.ndim == 2:
                raw = np.column_stack([raw, np.asarray(z["radii"]).reshape(-1)])
        else:
            raw = np.loadtxt(p, ndmin=2)
        if raw.ndim != 2 or raw.shape[1] not in (3, 4) or len(raw) == 0:
            raise SceneError(f"{r.path}.spheres_file: expected an (N, 3) array of centres "
                             "(and optional radii)")
        where = f"{r.path}.spheres_file"
    if not np.all(np.isfinite(raw)):
        raise SceneError(f"{r.path}: sphere centres must be finite")
    if raw.shape[1] == 4:
        if r.has("sphere_radius"):
            raise SceneError(f"{r.path}: give 'sphere_radius' or per-sphere radii in {where}, "
                             "not both")
        radii = raw[:, 3].copy()
        if (radii <= 0).any():
            raise SceneError(f"{where}: sphere radii must be > 0")
        return float(radii.max()), raw[:, :3].copy(), radii
    return None, raw, None


def _body(r: Fields, base_dir: Path) -> BodyConfig:
    name = r.str("name")
    # read first: a bad radius is named even when the rest of the body is missing too
    radius_given = r.num("sphere_radius", above=0.0) if r.has("sphere_radius") else None
    sources = [k for k in ("shape", "spheres", "spheres_file") if r.has(k)]
    if len(sources) != 1:
        raise SceneError(f"{r.path}: give exactly one of 'shape', 'spheres', 'spheres_file'")
    shape: dict = {}
    radii = None
    if r.has("shape"):
        radius = radius_given if radius_given is not None else r.num("sphere_radius")
        s = r.sub("shape")
        kind = s.str("kind", choices=("tblock", "box"))
        height = s.num("height", 2 * radius, above=0.0)
        if height < 2 * radius - 1e-9:
            raise SceneError(f"{s.path}.height: {height} is less than the spheres' diameter "
                             f"{2 * radius} (use a smaller sphere_radius)")
        if kind == "tblock":
            bar, stem = s.vec("bar", 2), s.vec("stem", 2)
            if (bar <= 0).any() or (stem <= 0).any():
                raise SceneError(f"{s.path}: bar and stem sizes must be > 0")
            spheres = tblock_spheres(tuple(bar), tuple(stem), radius, height)
            shape = {"kind": kind, "bar": bar.tolist(), "stem": stem.tolist()}
        else:
            size = s.vec("size", 2)
            if (size <= 0).any():
                raise SceneError(f"{s.path}.size: must be > 0")
            one = tblock_spheres((size[0], size[1]), (1e-9, 1e-9), radius)[:-1]
            spheres = _stack(one[:, :2], radius, height)
            spheres[:, 1] -= size[1] / 2
            shape = {"kind": kind, "size": size.tolist()}
        if s.has("height"):
            shape["height"] = height
        s.done()
    else:
        given, spheres, radii = _radius_and_spheres(r, base_dir)
        radius = given if given is not None else (
            radius_given if radius_given is not None else r.num("sphere_radius"))
    com = r.vec("com", 3) if r.has("com") else None
    init = Pose.read(r.sub("init_pose"))
    goal = Pose.read(r.sub("goal_pose")) if r.has("goal_pose") else None
    color = _color(r, "color", [0.8, 0.3, 0.2])
    b = BodyConfig(name=name, spheres=spheres, radius=radius,
                   mass=r.num("mass", above=0.0),
                   friction=r.num("friction", 0.5, lo=0.0), init=init, goal=goal, color=color,
                   visual_forces=r.bool("visual_forces", True),
                   correction_dofs=r.str("correction_dofs", "planar", choices=("planar", "full")),
                   shape=shape, radii=radii, explicit_com=com,
                   collision=r.str("collision", "spheres", choices=("spheres", "shape")))
    if b.collision == "shape" and not shape:
        raise SceneError(f"{r.path}.collision: 'shape' needs the body's 'shape' (a tblock or "
                         "box); a body of explicit spheres collides as its spheres")
    r.done()
    return b


def _color(r: Fields, key: str, default: list[float]) -> np.ndarray:
    c = r.vec(key, 3, default)
    if (c < 0).any() or (c > 1).any():
        raise SceneError(f"{r.path}.{key}: components must lie in [0, 1]")
    return c


def _robot(r: Fields) -> RobotConfig:
    q = r.vec("q_init", DOF)
    bad = np.nonzero((q < Q_MIN) | (q > Q_MAX))[0]
    if len(bad):
        j = int(bad[0])
        raise SceneError(
            f"{r.path}.q_init: joint {j + 1} = {q[j]} outside [{Q_MIN[j]}, {Q_MAX[j]}]")
    kp, kv = r.vec("kp", DOF), r.vec("kv", DOF)
    if (kp <= 0).any() or (kv < 0).any():
        raise SceneError(f"{r.path}: kp must be > 0 and kv >= 0")
    tool = ToolConfig()
    if r.has("tool"):
        t = r.sub("tool")
        tool = ToolConfig(link=t.str("link", "panda_hand"),
                          radius=t.num("radius", 0.012, above=0),
                          length=t.num("length", 0.10, above=0),
                          offset=t.num("offset", 0.0), mass=t.num("mass", 0.1, lo=0),
                          friction=t.num("friction", 0.3, lo=0),
                          color=_color(t, "color", [0.12, 0.12, 0.12]))
        t.done()
    base = Pose.read(r.sub("base")) if r.has("base") else RobotConfig().base
    link_colors = {}
    if r.has("link_colors"):
        lc = r.sub("link_colors")
        link_colors = {str(k): _color(lc, k, None) for k in list(lc.d)}
        lc.done()
    cfg = RobotConfig(model=r.str("model", "panda", choices=("panda",)), base=base, q_init=q,
                      kp=kp, kv=kv, armature=r.num("armature", 0.1, lo=0),
                      gravcomp=r.bool("gravcomp", True), tool=tool,
                      color=_color(r, "color", [0.92, 0.92, 0.92]), link_colors=link_colors)
    r.done()
    return cfg


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world transform (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise SceneError("camera look_at: 'up' is parallel to the viewing direction")
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def _camera(r: Fields) -> CameraConfig:
    name = r.str("name")
    w, h = r.int("width", lo=1), r.int("height", lo=1)
    if r.has("fovy_deg"):
        fovy = math.radians(r.num("fovy_deg", lo=1.0, hi=179.0))
        f = 0.5 * h / math.tan(fovy / 2)
        K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    else:
        k = r.vec("intrinsics", 4)  # fx, fy, cx, cy
        if k[0] <= 0 or k[1] <= 0:
            raise SceneError(f"{r.path}.intrinsics: fx and fy must be > 0")
        K = np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1.0]])
    if r.has("look_at"):
        la = r.sub("look_at")
        T = look_at(la.vec("eye", 3), la.vec("target", 3), la.vec("up", 3, [0, 0, 1]))
        la.done()
    else:
        T = r.array("T", (4, 4))
        if np.abs(T[:3, :3] @ T[:3, :3].T - np.eye(3)).max() > 1e-4:
            raise SceneError(f"{r.path}.T: must be a 4x4 rigid transform")
    c = CameraConfig(name=name, real=r.bool("real", False), width=w, height=h, K=K, T=T,
                     attach=r.str("attach", ""), rate=r.num("rate", 10.0, lo=0))
    r.done()
    return c


def parse_scene(text: str, path: str = "", base_dir: Path | None = None) -> Scene:
    """Parse and validate scene YAML text."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise SceneError(yaml_error(path or "scene", e)) from None
    r = _fields(data, "")
    base_dir = base_dir or Path(".")
    phys = PhysicsConfig()
    if r.has("physics"):
        p = r.sub("physics")
        phys = PhysicsConfig(rate=p.num("rate", 60.0, lo=1.0, hi=2000.0),
                             substeps=p.int("substeps", 8, lo=1),
                             gravity=p.vec("gravity", 3, [0.0, 0.0, -9.81]),
                             integrator=p.str("integrator", "implicitfast",
                                              choices=("euler", "implicitfast", "implicit")),
                             cone=p.str("cone", "elliptic", choices=("elliptic", "pyramidal")),
                             iterations=p.int("iterations", 50, lo=1))
        p.done()
    ground = GroundConfig()
    if r.has("ground"):
        g = r.sub("ground")
        ground = GroundConfig(z=g.num("z", 0.0), friction=g.num("friction", 0.5, lo=0.0),
                              color=_color(g, "color", [0.62, 0.58, 0.52]),
                              size=g.vec("size", 2, [1.2, 1.2]),
                              center=g.vec("center", 2, [0.0, 0.0]))
        if (ground.size <= 0).any():
            raise SceneError("ground.size: half extents must be > 0")
        g.done()
    raw_bodies = r.raw("bodies", [])
    if not isinstance(raw_bodies, list):
        raise SceneError("bodies: must be a list")
    bodies = [_body(_fields(b, f"bodies[{i}]"), base_dir) for i, b in enumerate(raw_bodies)]
    names = [b.name for b in bodies]
    if len(set(names)) != len(names):
        raise SceneError(f"bodies: names must be unique, got {names}")
    robot = _robot(r.sub("robot"))
    raw_cams = r.raw("cameras", [])
    if not isinstance(raw_cams, list):
        raise SceneError("cameras: must be a list")
    cams = [_camera(_fields(c, f"cameras[{i}]")) for i, c in enumerate(raw_cams)]
    if len({c.name for c in cams}) != len(cams):
        raise SceneError("cameras: names must be unique")
    corr = CorrectionConfig()
    if r.has("correction"):
        c = r.sub("correction")
        d = CorrectionConfig()
        num = {k: c.num(k, getattr(d, k), lo=0) for k in (
            "lr_pos", "lr_rot", "kp_force", "ki_force", "kd_force", "kp_torque", "ki_torque",
            "kd_torque", "integral_limit", "max_force", "max_torque", "stale_s",
            "appearance_rate", "measured_arm_s", "robot_margin")}
        if num["robot_margin"] > 0.1:
            c.fail("robot_margin", f"must lie in [0, 0.1] (a fraction of the image width), "
                   f"got {num['robot_margin']}")
        if num["appearance_rate"] > 0.5:
            c.fail("appearance_rate", f"must lie in [0, 0.5], got {num['appearance_rate']}")
        masks = _masks(c, base_dir, [k.name for k in cams if k.real]) if c.has("masks") else {}
        corr = CorrectionConfig(iterations=c.int("iterations", d.iterations, lo=0),
                                loss=c.str("loss", d.loss, choices=("l1", "l2", "huber")),
                                masks=masks, pipelined=c.bool("pipelined", d.pipelined),
                                **num)
        c.done()
    appearance = ""
    if r.has("appearance"):
        f = Path(r.str("appearance"))
        f = f if f.is_absolute() else base_dir / f
        if not f.is_file():
            raise SceneError(f"appearance: no such file {str(f)!r} (a path relative to the "
                             f"scene file, written by 'twind scene appearance')")
        appearance = str(f)
    scene = Scene(name=r.str("name", Path(path).stem or "scene"), physics=phys, ground=ground,
                  bodies=bodies, robot=robot, cameras=cams, correction=corr, source=text,
                  path=path, appearance=appearance,
                  appearance_digest=(hashlib.sha256(Path(appearance).read_bytes()).hexdigest()
                                     if appearance else ""))
    r.done()
    _check_links(scene)
    return scene


# physics/model.py drops the fingers: the pusher tool replaces them
_LINKS_REPLACED_BY_TOOL = ("panda_leftfinger", "panda_rightfinger")


@lru_cache(maxsize=1)
def robot_links() -> tuple[str, ...]:
    """Link names of the twin's Panda (its URDF's links, less the fingers the tool replaces)."""
    from .physics.model import panda_urdf  # the one place that finds the URDF

    root = ElementTree.parse(panda_urdf()).getroot()
    return tuple(n for n in (e.get("name") for e in root.iter("link"))
                 if n and n not in _LINKS_REPLACED_BY_TOOL)


def _check_links(scene: Scene) -> None:
    """Every robot link a scene names exists, so a typo fails at load, not every tick."""
    refs = [("robot.tool.link", scene.robot.tool.link)]
    refs += [(f"robot.link_colors.{k}", k) for k in scene.robot.link_colors]
    for i, cam in enumerate(scene.cameras):
        if cam.attach:
            refs.append((f"cameras[{i}].attach (camera {cam.name!r})", cam.attach))
    try:
        links = robot_links()
    except (ImportError, FileNotFoundError):
        return  # a machine without the robot model (a camera's); the twin's build needs it
    except (OSError, ElementTree.ParseError) as e:
        raise SceneError(f"cannot check robot link names: the Panda URDF is unreadable ({e})"
                         ) from None
    for where, link in refs:
        if link not in links:
            raise SceneError(f"{where}: unknown robot link {link!r} (links: {', '.join(links)})")


def _masks(c: Fields, base_dir: Path, real: list[str]) -> dict[str, CameraMask]:
    raw = c.raw("masks")
    if not isinstance(raw, dict):
        raise SceneError(f"{c.path}.masks: must be a mapping of real camera names")
    out = {}
    for name in raw:
        r = _fields(raw[name], f"{c.path}.masks.{name}")
        if name not in real:
            raise SceneError(f"{r.path}: {name!r} is not a real camera (real cameras: {real})")
        rects = r.raw("ignore", [])
        if not isinstance(rects, list):
            raise SceneError(f"{r.path}.ignore: must be a list of [u0, v0, u1, v1]")
        ignore = []
        for i, q in enumerate(rects):
            a = np.asarray(q, dtype=np.float64) if isinstance(q, list) else np.zeros(0)
            if (a.shape != (4,) or not np.isfinite(a).all() or (a < 0).any() or (a > 1).any()
                    or a[0] >= a[2] or a[1] >= a[3]):
                raise SceneError(f"{r.path}.ignore[{i}]: need [u0, v0, u1, v1], fractions of "
                                 f"the image in [0, 1] with u0 < u1 and v0 < v1, got {q!r}")
            ignore.append(tuple(float(x) for x in a))
        image = None
        if r.has("image"):
            f = Path(r.str("image"))
            f = f if f.is_absolute() else base_dir / f
            if not f.is_file():
                raise SceneError(f"{r.path}.image: no such file {str(f)!r}")
            image = str(f)
        r.done()
        out[name] = CameraMask(ignore, image)
    return out


def with_real_cameras(source: str, width: int, height: int) -> str:
    """Scene YAML text with every real camera resized: the same lens delivering smaller
    images (K rescaled as a camera's lower-resolution mode, or the lab, does it)."""
    d = yaml.safe_load(source)
    for c in d.get("cameras", []):
        if c.get("real"):
            if "fovy_deg" in c:  # made explicit: fovy at the new size is another lens
                f = 0.5 * c["height"] / math.tan(math.radians(c.pop("fovy_deg")) / 2)
                c["intrinsics"] = [f, f, c["width"] / 2, c["height"] / 2]
            if "intrinsics" in c:
                fx, fy, cx, cy = c["intrinsics"]
                sx, sy = width / c["width"], height / c["height"]
                # OpenCV pixel centres are integers: the image edge is at -0.5
                c["intrinsics"] = [fx * sx, fy * sy, (cx + 0.5) * sx - 0.5,
                                   (cy + 0.5) * sy - 0.5]
            c["width"], c["height"] = width, height
    return yaml.safe_dump(d, sort_keys=False)


def with_real_camera_size(scene: Scene, width: int, height: int) -> Scene:
    """``scene`` with every real camera delivering ``width`` x ``height`` images (the same
    lenses, ``with_real_cameras``), keeping the scene's identity (``Scene.hash``)."""
    if not (8 <= width <= 4096 and 8 <= height <= 4096):
        raise SceneError(f"real camera size must lie in 8..4096, got {width}x{height}")
    out = parse_scene(with_real_cameras(scene.source, width, height), scene.path,
                      Path(scene.path).parent)
    return dataclasses.replace(out, identity_source=scene.identity_source or scene.source)


def shipped_scenes() -> list[str]:
    """Names of the scenes shipped as package data."""
    return sorted(p.name for p in resources.files("realissim.twind.scenes").iterdir()
                  if p.name.endswith(".yaml"))


def load_scene(name_or_path: str | Path) -> Scene:
    """Load a scene from a file path, or by name from the shipped scenes."""
    p = Path(name_or_path)
    if p.exists():
        return parse_scene(p.read_text(), str(p), p.parent)
    name = p.name if p.suffix else p.name + ".yaml"
    res = resources.files("realissim.twind.scenes") / name
    if res.is_file():
        with resources.as_file(res) as rp:
            return parse_scene(rp.read_text(), str(rp), rp.parent)
    raise SceneError(f"scene {str(name_or_path)!r}: no such file, and no shipped scene of that "
                     f"name (shipped: {', '.join(shipped_scenes())})")
