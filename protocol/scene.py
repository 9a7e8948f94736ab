"""``SceneDescription``: what a client needs to know about the twin's scene, one typed message.

The daemon builds it from its parsed scene (``realissim.twind.describe``) and serves
it on the ``scene`` queryable; the recorder stores it at the start of every
recording; the dashboard, teleop, the scripted expert and camera tools read it. A
client therefore needs no scene parser and no physics. The layout is
``protocol/README.md``'s ``scene`` section.

Frames: positions in the world frame (metres), quaternions (w, x, y, z). A body's
``spheres`` and ``com`` are in its body frame, whose origin is the body's pose (the
``pos`` of ``State.bodies``); ``com`` is where the centre of mass sits in that frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .limits import DOF, JOINT_NAMES, Q_MAX, Q_MIN
from .messages import BodyPose, Message, ProtocolError, fields
from .poses import quat_normalize
from .strict import MISSING


# Readers in the style of this module (a ``where`` prefix such as "bodies.tblock: "), on the
# one strict reader of the protocol.
def _f(d: Any, where: str):
    return fields(d, where.strip().rstrip(":").strip())


def _get(d: dict, name: str, default: Any = MISSING, where: str = "") -> Any:
    return _f(d, where).get(name, default)


def _arr(d: dict, name: str, shape: tuple, default: Any = MISSING, where: str = "") -> np.ndarray:
    return _f(d, where).array(name, shape, default)


def _int(d: dict, name: str, default: Any = MISSING, lo: int | None = None,
         where: str = "") -> int:
    return _f(d, where).int(name, default, lo=lo)


def _num(d: dict, name: str, default: Any = MISSING, lo: float | None = None,
         where: str = "") -> float:
    return _f(d, where).num(name, default, lo=lo)


def _str(d: dict, name: str, default: Any = MISSING, where: str = "") -> str:
    return _f(d, where).str(name, default)


def _quat(d: dict, name: str, where: str = "") -> np.ndarray:
    f = _f(d, where)
    try:
        return quat_normalize(f.array(name, 4), 1e-6)
    except ValueError:
        f.fail(name, "is a zero quaternion")
        raise

MAX_BODIES = 64
MAX_CAMERAS = 64
MAX_SPHERES = 100_000


def _map(d: dict, name: str, where: str = "") -> dict:
    v = _get(d, name, where=where)
    if not isinstance(v, dict):
        raise ProtocolError(f"{where}field '{name}' must be a map, got {type(v).__name__}")
    return v


def _list(d: dict, name: str, limit: int, where: str = "") -> list:
    v = _get(d, name, where=where)
    if not isinstance(v, list):
        raise ProtocolError(f"{where}field '{name}' must be a list, got {type(v).__name__}")
    if len(v) > limit:
        raise ProtocolError(f"{where}field '{name}' has {len(v)} entries, at most {limit}")
    return v


def _pose_wire(p: BodyPose) -> dict:
    return {"pos": np.asarray(p.pos, np.float64), "quat": np.asarray(p.quat, np.float64)}


def _pose(d: Any, name: str, where: str) -> BodyPose:
    if not isinstance(d, dict):
        raise ProtocolError(f"{where}field '{name}' must be a map with 'pos' and 'quat'")
    w = f"{where[:-2]}.{name}: " if where else f"{name}: "
    return BodyPose(_arr(d, "pos", (3,), where=w), _quat(d, "quat", where=w))


def _bool(d: dict, name: str, default: Any = ..., where: str = "") -> bool:
    v = _get(d, name, default, where)
    if not isinstance(v, bool):
        raise ProtocolError(f"{where}field '{name}' must be true or false, got {type(v).__name__}")
    return v


def _color(d: dict, name: str, default: Any = ..., where: str = "") -> np.ndarray:
    c = _arr(d, name, (3,), default, where)
    if c.min() < 0.0 or c.max() > 1.0:
        raise ProtocolError(f"{where}field '{name}' components must lie in [0, 1]")
    return c


@dataclass
class BodyDescription:
    """A rigid body made of spheres; poses are of its body-frame origin."""

    name: str
    spheres: np.ndarray  # (K, 3) sphere centres, body frame
    radius: float  # the largest sphere's radius (every sphere's, for fixed-radius bodies)
    mass: float
    color: np.ndarray  # (3,) RGB in [0, 1]
    init: BodyPose
    goal: BodyPose | None
    com: np.ndarray  # (3,) centre of mass in the body frame (the origin is the pose)
    shape: dict = field(default_factory=dict)  # generator parameters ("kind": "tblock", ...)
    visual_forces: bool = True
    radii: np.ndarray | None = None  # (K,) per-sphere radii; None: all ``radius``

    def __post_init__(self) -> None:
        if self.radii is None:
            self.radii = np.full(len(self.spheres), float(self.radius))

    def to_wire(self) -> dict:
        return {"name": self.name, "spheres": np.asarray(self.spheres, np.float64),
                "radius": float(self.radius), "radii": np.asarray(self.radii, np.float64),
                "mass": float(self.mass),
                "color": np.asarray(self.color, np.float64), "init": _pose_wire(self.init),
                "goal": None if self.goal is None else _pose_wire(self.goal),
                "com": np.asarray(self.com, np.float64), "shape": _plain(self.shape),
                "visual_forces": bool(self.visual_forces)}

    @classmethod
    def parse(cls, d: Any, i: int) -> BodyDescription:
        if not isinstance(d, dict):
            raise ProtocolError(f"bodies[{i}] must be a map")
        name = _str(d, "name", where=f"bodies[{i}]: ")
        w = f"bodies.{name}: "
        spheres = _arr(d, "spheres", (-1, 3), where=w)
        if not 1 <= len(spheres) <= MAX_SPHERES:
            raise ProtocolError(f"{w}field 'spheres' must have 1..{MAX_SPHERES} rows")
        shape = d.get("shape", {})
        if not isinstance(shape, dict):
            raise ProtocolError(f"{w}field 'shape' must be a map")
        goal = d.get("goal")
        radius = _num(d, "radius", lo=0.0, where=w)
        # "radii" is newer than "radius": a description without it has equal spheres
        radii = _arr(d, "radii", (len(spheres),), where=w) if "radii" in d else None
        if radii is not None and (not np.all(radii > 0) or radii.max() > radius + 1e-9):
            raise ProtocolError(f"{w}field 'radii' must be > 0 and at most 'radius' ({radius})")
        return cls(name, spheres, radius,
                   _num(d, "mass", lo=0.0, where=w), _color(d, "color", where=w),
                   _pose(_get(d, "init", where=w), "init", w),
                   None if goal is None else _pose(goal, "goal", w),
                   _arr(d, "com", (3,), where=w), dict(shape),
                   _bool(d, "visual_forces", True, where=w), radii)


@dataclass
class CameraDescription:
    """A pinhole camera; ``T`` camera-to-world, or camera-to-link when ``attach`` names a link."""

    name: str
    real: bool
    width: int
    height: int
    K: np.ndarray  # (3, 3), OpenCV convention
    T: np.ndarray  # (4, 4)
    attach: str = ""
    rate: float = 10.0  # render publish rate of a virtual camera (Hz)

    def to_wire(self) -> dict:
        return {"name": self.name, "real": bool(self.real), "width": int(self.width),
                "height": int(self.height), "K": np.asarray(self.K, np.float64),
                "T": np.asarray(self.T, np.float64), "attach": self.attach,
                "rate": float(self.rate)}

    @classmethod
    def parse(cls, d: Any, i: int) -> CameraDescription:
        if not isinstance(d, dict):
            raise ProtocolError(f"cameras[{i}] must be a map")
        name = _str(d, "name", where=f"cameras[{i}]: ")
        w = f"cameras.{name}: "
        K = _arr(d, "K", (3, 3), where=w)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ProtocolError(f"{w}field 'K' needs positive focal lengths")
        return cls(name, _bool(d, "real", where=w), _int(d, "width", lo=1, where=w),
                   _int(d, "height", lo=1, where=w), K, _arr(d, "T", (4, 4), where=w),
                   _str(d, "attach", "", where=w), _num(d, "rate", 10.0, lo=0.0, where=w))


@dataclass
class ToolDescription:
    """The cylindrical pusher along the z axis of ``link``, from ``offset`` to the tip."""

    link: str = "panda_hand"
    radius: float = 0.012
    length: float = 0.10
    offset: float = 0.0

    @property
    def tip_offset(self) -> float:
        """Distance of the pusher tip from the link origin along its z axis (m)."""
        return self.offset + self.length

    def to_wire(self) -> dict:
        return {"link": self.link, "radius": float(self.radius), "length": float(self.length),
                "offset": float(self.offset), "tip_offset": self.tip_offset}

    @classmethod
    def parse(cls, d: dict) -> ToolDescription:
        w = "robot.tool: "
        t = cls(_str(d, "link", where=w), _num(d, "radius", lo=0.0, where=w),
                _num(d, "length", lo=0.0, where=w), _num(d, "offset", 0.0, where=w))
        if "tip_offset" in d and abs(_num(d, "tip_offset", where=w) - t.tip_offset) > 1e-9:
            raise ProtocolError(f"{w}field 'tip_offset' must equal offset + length")
        return t


@dataclass
class RobotDescription:
    """The arm: model, joint order, initial q, joint limits, base pose and tool."""

    model: str
    q_init: np.ndarray  # (7,)
    base: BodyPose
    tool: ToolDescription
    joints: tuple[str, ...] = JOINT_NAMES
    q_min: np.ndarray = field(default_factory=lambda: Q_MIN.copy())
    q_max: np.ndarray = field(default_factory=lambda: Q_MAX.copy())
    color: np.ndarray = field(default_factory=lambda: np.array([0.92, 0.92, 0.92]))

    def to_wire(self) -> dict:
        return {"model": self.model, "joints": list(self.joints),
                "q_init": np.asarray(self.q_init, np.float64),
                "q_min": np.asarray(self.q_min, np.float64),
                "q_max": np.asarray(self.q_max, np.float64), "base": _pose_wire(self.base),
                "tool": self.tool.to_wire(), "color": np.asarray(self.color, np.float64)}

    @classmethod
    def parse(cls, d: dict) -> RobotDescription:
        w = "robot: "
        joints = d.get("joints", list(JOINT_NAMES))
        if (not isinstance(joints, list) or len(joints) != DOF
                or not all(isinstance(j, str) for j in joints)):
            raise ProtocolError(f"{w}field 'joints' must be {DOF} joint names")
        # recordings made before the limits were part of the description hold none
        q_min = _arr(d, "q_min", (DOF,), Q_MIN, where=w)
        q_max = _arr(d, "q_max", (DOF,), Q_MAX, where=w)
        if np.any(q_min >= q_max):
            raise ProtocolError(f"{w}field 'q_min' must lie below 'q_max'")
        q_init = _arr(d, "q_init", (DOF,), where=w)
        if np.any(q_init < q_min - 1e-3) or np.any(q_init > q_max + 1e-3):
            raise ProtocolError(f"{w}field 'q_init' lies outside the joint limits")
        return cls(_str(d, "model", where=w), q_init, _pose(_get(d, "base", where=w), "base", w),
                   ToolDescription.parse(_map(d, "tool", where=w)), tuple(joints), q_min, q_max,
                   _color(d, "color", np.array([0.92, 0.92, 0.92]), where=w))


@dataclass
class GroundDescription:
    """The table plane: height, half sizes in x and y about ``center`` (world x, y), colour."""

    z: float = 0.0
    size: np.ndarray = field(default_factory=lambda: np.array([1.2, 1.2]))
    color: np.ndarray = field(default_factory=lambda: np.array([0.62, 0.58, 0.52]))
    center: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def to_wire(self) -> dict:
        return {"z": float(self.z), "size": np.asarray(self.size, np.float64),
                "color": np.asarray(self.color, np.float64),
                "center": np.asarray(self.center, np.float64)}

    @classmethod
    def parse(cls, d: dict) -> GroundDescription:
        w = "ground: "
        size = _arr(d, "size", (2,), where=w)
        if size.min() <= 0:
            raise ProtocolError(f"{w}field 'size' must be positive")
        # "center" is newer than the rest: an answer without it has the plane about the origin
        return cls(_num(d, "z", where=w), size, _color(d, "color", where=w),
                   _arr(d, "center", (2,), where=w) if "center" in d else np.zeros(2))


@dataclass
class SceneDescription(Message):
    """The ``scene`` queryable's answer and a recording's ``scene/description``."""

    KIND: ClassVar[str] = "scene"
    name: str
    hash: str
    scene_yaml: str
    rate: float  # twin ticks per second
    substeps: int  # physics steps per tick
    bodies: list[BodyDescription]
    cameras: list[CameraDescription]
    robot: RobotDescription
    ground: GroundDescription

    def body(self, name: str) -> BodyDescription:
        """The body called ``name`` (KeyError naming the bodies there are)."""
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(f"the scene has no body {name!r} (bodies: {[b.name for b in self.bodies]})")

    def camera(self, name: str) -> CameraDescription:
        """The camera called ``name`` (KeyError naming the cameras there are)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"the scene has no camera {name!r} "
                       f"(cameras: {[c.name for c in self.cameras]})")

    def to_wire(self) -> dict:
        return {"name": self.name, "hash": self.hash, "scene_yaml": self.scene_yaml,
                "static": {"rate": float(self.rate), "substeps": int(self.substeps),
                           "bodies": [b.to_wire() for b in self.bodies],
                           "cameras": [c.to_wire() for c in self.cameras],
                           "robot": self.robot.to_wire(), "ground": self.ground.to_wire()}}

    def to_fields(self) -> dict:
        """The answer fields of the ``scene`` queryable: ``reply(True, **d.to_fields())``."""
        return self.to_wire()

    @classmethod
    def parse(cls, d: dict) -> SceneDescription:
        st = _map(d, "static")
        w = "static: "
        bodies = [BodyDescription.parse(b, i)
                  for i, b in enumerate(_list(st, "bodies", MAX_BODIES, where=w))]
        cameras = [CameraDescription.parse(c, i)
                   for i, c in enumerate(_list(st, "cameras", MAX_CAMERAS, where=w))]
        for what, names in (("bodies", [b.name for b in bodies]),
                            ("cameras", [c.name for c in cameras])):
            if len(set(names)) != len(names):
                raise ProtocolError(f"static.{what}: names repeat ({names})")
        return cls(_str(d, "name"), _str(d, "hash"), _str(d, "scene_yaml", ""),
                   _num(st, "rate", lo=1e-3, where=w), _int(st, "substeps", lo=1, where=w),
                   bodies, cameras, RobotDescription.parse(_map(st, "robot", where=w)),
                   GroundDescription.parse(_map(st, "ground", where=w)))

    @classmethod
    def from_legacy_static(cls, static: Any, scene_yaml: str = "") -> SceneDescription:
        """Read the ``scene/static`` map of recordings written before this message existed."""
        if not isinstance(static, dict):
            raise ProtocolError("scene/static: payload must be a map")
        d = {"v": static.get("v", 1), "name": static.get("name", ""),
             "hash": static.get("hash", ""), "scene_yaml": scene_yaml, "static": static}
        return cls.from_wire(d)


def _plain(v: Any) -> Any:
    """Generator parameters as msgpack-friendly values (tuples become lists)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v

