"""Typed messages of the wire protocol, with validation at the edge.

Each message is a dataclass with ``to_wire() -> dict`` and ``from_wire(dict)``;
``from_wire`` raises :class:`ProtocolError` naming the bad field. The spec of
every field is ``protocol/README.md``; a field that is not there does not exist.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .codec import DecodeError, decode, encode
from .keys import SCHEMA_VERSION
from .limits import DOF, Q_MAX, Q_MIN
from .poses import quat_normalize

MODES = ("online", "offline")
# Joint targets may sit this far outside the datasheet limits (numerical slack
# for targets computed by IK right at a limit); anything further is rejected.
Q_TOLERANCE = 1e-3
MAX_WAYPOINTS = 1024
MAX_HORIZON_S = 60.0


class ProtocolError(ValueError):
    """A message that breaks the protocol; ``str(err)`` is the reason sent on ``events``."""


# ---------------------------------------------------------------- field checks
def _get(d: dict, name: str, default: Any = ..., where: str = "") -> Any:
    if name in d:
        return d[name]
    if default is ...:
        raise ProtocolError(f"{where}missing field '{name}'")
    return default


def _num(d: dict, name: str, default: Any = ..., lo: float | None = None,
         hi: float | None = None, where: str = "") -> float:
    v = _get(d, name, default, where)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ProtocolError(f"{where}field '{name}' must be a number, got {type(v).__name__}")
    v = float(v)
    if not np.isfinite(v):
        raise ProtocolError(f"{where}field '{name}' is not finite ({v})")
    if lo is not None and v < lo:
        raise ProtocolError(f"{where}field '{name}' = {v} is below {lo}")
    if hi is not None and v > hi:
        raise ProtocolError(f"{where}field '{name}' = {v} is above {hi}")
    return v


def _int(d: dict, name: str, default: Any = ..., lo: int | None = None, where: str = "") -> int:
    v = _get(d, name, default, where)
    if isinstance(v, bool) or not isinstance(v, int | np.integer):
        raise ProtocolError(f"{where}field '{name}' must be an integer, got {type(v).__name__}")
    if lo is not None and v < lo:
        raise ProtocolError(f"{where}field '{name}' = {v} is below {lo}")
    return int(v)


def _str(d: dict, name: str, default: Any = ..., choices: tuple | None = None,
         where: str = "") -> str:
    v = _get(d, name, default, where)
    if not isinstance(v, str):
        raise ProtocolError(f"{where}field '{name}' must be a string, got {type(v).__name__}")
    if choices is not None and v not in choices:
        raise ProtocolError(f"{where}field '{name}' = {v!r} is not one of {list(choices)}")
    return v


def as_array(v: Any, name: str, shape: tuple, finite: bool = True, where: str = "") -> np.ndarray:
    """Coerce a wire value (ndarray map or nested list) to float64 of ``shape`` (-1 = any)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ProtocolError(f"{where}field '{name}' is not a numeric array ({e})") from None
    if a.ndim != len(shape) or any(s != -1 and s != n for s, n in zip(shape, a.shape)):
        want = "x".join("N" if s == -1 else str(s) for s in shape) or "scalar"
        got = "x".join(str(n) for n in a.shape) or "scalar"
        raise ProtocolError(f"{where}field '{name}' has shape {got}, expected {want}")
    if finite and not np.all(np.isfinite(a)):
        raise ProtocolError(f"{where}field '{name}' contains NaN or Inf")
    return a


def _arr(d: dict, name: str, shape: tuple, default: Any = ..., where: str = "") -> np.ndarray:
    return as_array(_get(d, name, default, where), name, shape, where=where)


def check_joint_limits(q: np.ndarray, name: str = "q") -> None:
    """Raise ProtocolError if any joint value of ``q`` (…, 7) is outside Franka's limits."""
    lo = q < Q_MIN - Q_TOLERANCE
    hi = q > Q_MAX + Q_TOLERANCE
    if lo.any() or hi.any():
        bad = np.argwhere(lo | hi)[0]
        j = int(bad[-1])
        val = float(q[tuple(bad)])
        raise ProtocolError(
            f"field '{name}' joint {j + 1} = {val:.4f} rad is outside the Franka limit "
            f"[{Q_MIN[j]:.4f}, {Q_MAX[j]:.4f}]" + (f" (row {int(bad[0])})" if q.ndim > 1 else "")
        )


def _quat(d: dict, name: str, where: str = "") -> np.ndarray:
    q = _arr(d, name, (4,), where=where)
    try:
        # scaled before the norm: 1e200 components must not overflow to a zero quaternion
        return quat_normalize(q, eps=1e-300)
    except ValueError as e:
        raise ProtocolError(f"{where}field '{name}': {e}") from None


# ---------------------------------------------------------------- base class
@dataclass
class Message:
    """Base: every wire message carries ``v``; subclasses define their fields."""

    KIND: ClassVar[str] = "message"

    def to_wire(self) -> dict:
        raise NotImplementedError  # every concrete message overrides this

    @classmethod
    def parse(cls, d: dict) -> Message:
        raise NotImplementedError  # every concrete message overrides this

    def encode(self) -> bytes:
        """The message as a msgpack payload."""
        return encode({"v": SCHEMA_VERSION, **self.to_wire()})

    @classmethod
    def from_wire(cls, d: Any) -> Any:
        """Validate a decoded map and build the message, or raise ProtocolError."""
        if not isinstance(d, dict):
            raise ProtocolError(f"{cls.KIND}: payload must be a map, got {type(d).__name__}")
        v = d.get("v")
        if v is None:
            raise ProtocolError(f"{cls.KIND}: missing schema version field 'v'")
        if v != SCHEMA_VERSION:
            raise ProtocolError(
                f"{cls.KIND}: unsupported schema version v={v!r} "
                f"(this twin speaks v={SCHEMA_VERSION})"
            )
        try:
            return cls.parse(d)
        except ProtocolError as e:
            raise ProtocolError(f"{cls.KIND}: {e}") from None

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Any:
        """Decode and validate a payload; raise ProtocolError with the reason."""
        try:
            d = decode(payload)
        except DecodeError as e:
            raise ProtocolError(f"{cls.KIND}: {e}") from None
        return cls.from_wire(d)


# ---------------------------------------------------------------- messages
@dataclass
class Trajectory(Message):
    """``cmd/trajectory``: m waypoints of (q' in R^7, progress) spread over ``horizon`` s."""

    KIND: ClassVar[str] = "cmd/trajectory"
    waypoints: np.ndarray  # (m, 8): q'(7) and progress in [0, 1]
    horizon: float = 1.0
    state_seq: int = -1
    id: str = ""

    def to_wire(self) -> dict:
        return {"waypoints": np.asarray(self.waypoints, np.float64), "horizon": self.horizon,
                "state_seq": self.state_seq, "id": self.id}

    @classmethod
    def parse(cls, d: dict) -> Trajectory:
        w = _arr(d, "waypoints", (-1, DOF + 1))
        if not 1 <= w.shape[0] <= MAX_WAYPOINTS:
            raise ProtocolError(
                f"field 'waypoints' must have 1..{MAX_WAYPOINTS} rows, got {w.shape[0]}")
        check_joint_limits(w[:, :DOF], "waypoints")
        p = w[:, DOF]
        if p.min() < -1e-6 or p.max() > 1 + 1e-6:
            raise ProtocolError("field 'waypoints' progress column must lie in [0, 1]")
        horizon = _num(d, "horizon", 1.0, lo=1e-3, hi=MAX_HORIZON_S)
        return cls(w, horizon, _int(d, "state_seq", -1), _str(d, "id", ""))


@dataclass
class BodyState:
    """Pose and twist of every free body, in scene order (world frame, quat w x y z)."""

    names: list[str]
    pos: np.ndarray  # (N, 3)
    quat: np.ndarray  # (N, 4)
    linvel: np.ndarray  # (N, 3)
    angvel: np.ndarray  # (N, 3)

    def to_wire(self) -> dict:
        return {"names": list(self.names), "pos": self.pos, "quat": self.quat,
                "linvel": self.linvel, "angvel": self.angvel}

    @classmethod
    def parse(cls, d: Any) -> BodyState:
        if not isinstance(d, dict):
            raise ProtocolError("field 'bodies' must be a map")
        names = _get(d, "names", where="bodies: ")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ProtocolError("bodies: field 'names' must be a list of strings")
        n = len(names)
        return cls(names, _arr(d, "pos", (n, 3)), _arr(d, "quat", (n, 4)),
                   _arr(d, "linvel", (n, 3)), _arr(d, "angvel", (n, 3)))


@dataclass
class State(Message):
    """``state``: the whole twin state of one tick."""

    KIND: ClassVar[str] = "state"
    seq: int
    sim_time: float
    wall_time: float
    mode: str
    q: np.ndarray
    qd: np.ndarray
    q_des: np.ndarray
    bodies: BodyState
    ee_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    traj_id: str = ""
    traj_index: int = -1
    traj_progress: float = 0.0
    traj_done: bool = True

    def to_wire(self) -> dict:
        return {"seq": self.seq, "sim_time": self.sim_time, "wall_time": self.wall_time,
                "mode": self.mode, "q": self.q, "qd": self.qd, "q_des": self.q_des,
                "bodies": self.bodies.to_wire(), "ee_pos": self.ee_pos,
                "traj": {"id": self.traj_id, "index": self.traj_index,
                         "progress": self.traj_progress, "done": self.traj_done}}

    @classmethod
    def parse(cls, d: dict) -> State:
        t = _get(d, "traj", {})
        if not isinstance(t, dict):
            raise ProtocolError("field 'traj' must be a map")
        return cls(_int(d, "seq", lo=0), _num(d, "sim_time"), _num(d, "wall_time"),
                   _str(d, "mode", choices=MODES), _arr(d, "q", (DOF,)), _arr(d, "qd", (DOF,)),
                   _arr(d, "q_des", (DOF,)), BodyState.parse(_get(d, "bodies")),
                   _arr(d, "ee_pos", (3,), np.zeros(3)), _str(t, "id", ""),
                   _int(t, "index", -1), _num(t, "progress", 0.0), bool(t.get("done", True)))


@dataclass
class RobotQ(Message):
    """``robot/q``: the twin's joint positions, small and sent every tick for the follower."""

    KIND: ClassVar[str] = "robot/q"
    seq: int
    stamp: float
    sim_time: float
    q: np.ndarray
    mode: str = "online"

    def to_wire(self) -> dict:
        return {"seq": self.seq, "stamp": self.stamp, "sim_time": self.sim_time,
                "q": np.asarray(self.q, np.float64), "mode": self.mode}

    @classmethod
    def parse(cls, d: dict) -> RobotQ:
        q = _arr(d, "q", (DOF,))
        check_joint_limits(q)
        return cls(_int(d, "seq", lo=0), _num(d, "stamp"), _num(d, "sim_time", 0.0), q,
                   _str(d, "mode", "online", choices=MODES))


@dataclass
class Event(Message):
    """``events``: a rejected message, a mode change, a warning."""

    KIND: ClassVar[str] = "events"
    kind: str  # "rejected" | "mode" | "warning" | "info" | "presence" | "record"
    reason: str
    source: str = ""
    level: str = "info"
    stamp: float = field(default_factory=time.time)
    detail: dict = field(default_factory=dict)

    def to_wire(self) -> dict:
        return {"kind": self.kind, "reason": self.reason, "source": self.source,
                "level": self.level, "stamp": self.stamp, "detail": self.detail}

    @classmethod
    def parse(cls, d: dict) -> Event:
        detail = d.get("detail", {})
        return cls(_str(d, "kind"), _str(d, "reason"), _str(d, "source", ""),
                   _str(d, "level", "info", choices=("debug", "info", "warning", "error")),
                   _num(d, "stamp", 0.0), detail if isinstance(detail, dict) else {})


@dataclass
class Sync(Message):
    """``sync``: tick timing and, in online mode, per-camera error and per-body wrench."""

    KIND: ClassVar[str] = "sync"
    seq: int
    stamp: float
    period_ms: float
    tick_ms: float
    phases_ms: dict[str, float]
    overruns: int
    cameras: dict[str, dict] = field(default_factory=dict)
    wrenches: dict[str, np.ndarray] = field(default_factory=dict)

    def to_wire(self) -> dict:
        return {"seq": self.seq, "stamp": self.stamp, "period_ms": self.period_ms,
                "tick_ms": self.tick_ms, "phases_ms": dict(self.phases_ms),
                "overruns": self.overruns, "cameras": self.cameras,
                "wrenches": {k: np.asarray(v, np.float64) for k, v in self.wrenches.items()}}

    @classmethod
    def parse(cls, d: dict) -> Sync:
        ph = _get(d, "phases_ms", {})
        cams = _get(d, "cameras", {})
        wr = _get(d, "wrenches", {})
        if not isinstance(ph, dict) or not isinstance(cams, dict) or not isinstance(wr, dict):
            raise ProtocolError("fields 'phases_ms', 'cameras', 'wrenches' must be maps")
        return cls(_int(d, "seq", lo=0), _num(d, "stamp"), _num(d, "period_ms"),
                   _num(d, "tick_ms"), {str(k): float(v) for k, v in ph.items()},
                   _int(d, "overruns", lo=0), cams,
                   {str(k): as_array(v, f"wrenches.{k}", (6,)) for k, v in wr.items()})


ENCODINGS = ("rgb8", "jpeg")


@dataclass
class CameraFrame(Message):
    """``camera/<name>/rgb`` and ``render/<cam>``: one image with its capture stamp."""

    KIND: ClassVar[str] = "camera/rgb"
    seq: int
    stamp: float
    width: int
    height: int
    data: bytes
    encoding: str = "rgb8"
    sim_time: float = -1.0  # lockstep worlds stamp frames with their sim time
    state_seq: int = -1  # renders: the twin state seq the image shows

    def to_wire(self) -> dict:
        return {"seq": self.seq, "stamp": self.stamp, "width": self.width,
                "height": self.height, "encoding": self.encoding, "data": bytes(self.data),
                "sim_time": self.sim_time, "state_seq": self.state_seq}

    @classmethod
    def parse(cls, d: dict) -> CameraFrame:
        w = _int(d, "width", lo=1)
        h = _int(d, "height", lo=1)
        enc = _str(d, "encoding", "rgb8", choices=ENCODINGS)
        data = _get(d, "data")
        if not isinstance(data, bytes | bytearray):
            raise ProtocolError("field 'data' must be bytes")
        if enc == "rgb8" and len(data) != w * h * 3:
            raise ProtocolError(
                f"field 'data' has {len(data)} bytes, rgb8 {w}x{h} needs {w * h * 3}")
        return cls(_int(d, "seq", lo=0), _num(d, "stamp"), w, h, bytes(data), enc,
                   _num(d, "sim_time", -1.0), _int(d, "state_seq", -1))

    def image(self) -> np.ndarray:
        """The frame as an (H, W, 3) uint8 RGB array (decodes JPEG with OpenCV)."""
        if self.encoding == "rgb8":
            return np.frombuffer(self.data, np.uint8).reshape(self.height, self.width, 3)
        import cv2

        bgr = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape[:2] != (self.height, self.width):
            raise ProtocolError("field 'data' is not a JPEG of the stated size")
        return bgr[:, :, ::-1].copy()

    @classmethod
    def from_image(cls, img: np.ndarray, seq: int, stamp: float, **kw: Any) -> CameraFrame:
        """Wrap an (H, W, 3) uint8 RGB array as an rgb8 frame."""
        img = np.ascontiguousarray(img, dtype=np.uint8)
        return cls(seq, stamp, img.shape[1], img.shape[0], img.tobytes(), "rgb8", **kw)


@dataclass
class CameraInfo(Message):
    """``camera/<name>/info``: pinhole intrinsics K and the camera pose in the world."""

    KIND: ClassVar[str] = "camera/info"
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    T_world_cam: np.ndarray  # (4, 4), OpenCV camera frame (x right, y down, z forward)

    def to_wire(self) -> dict:
        return {"width": self.width, "height": self.height, "K": np.asarray(self.K, np.float64),
                "T_world_cam": np.asarray(self.T_world_cam, np.float64)}

    @classmethod
    def parse(cls, d: dict) -> CameraInfo:
        K = _arr(d, "K", (3, 3))
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ProtocolError("field 'K' must have positive focal lengths")
        T = _arr(d, "T_world_cam", (4, 4))
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
            raise ProtocolError("field 'T_world_cam' rotation is not orthonormal")
        return cls(_int(d, "width", lo=1), _int(d, "height", lo=1), K, T)


@dataclass
class RobotMeasured(Message):
    """``robot/measured``: what the follower measured on the real robot."""

    KIND: ClassVar[str] = "robot/measured"
    seq: int
    stamp: float
    q: np.ndarray
    dq: np.ndarray
    status: str
    tracking_error: float
    twin_seq: int = -1

    def to_wire(self) -> dict:
        return {"seq": self.seq, "stamp": self.stamp, "q": np.asarray(self.q, np.float64),
                "dq": np.asarray(self.dq, np.float64), "status": self.status,
                "tracking_error": self.tracking_error, "twin_seq": self.twin_seq}

    @classmethod
    def parse(cls, d: dict) -> RobotMeasured:
        return cls(_int(d, "seq", lo=0), _num(d, "stamp"), _arr(d, "q", (DOF,)),
                   _arr(d, "dq", (DOF,)), _str(d, "status"), _num(d, "tracking_error", lo=0),
                   _int(d, "twin_seq", -1))


@dataclass
class BodyPose:
    """A pose in a reset request."""

    pos: np.ndarray
    quat: np.ndarray


@dataclass
class ResetRequest(Message):
    """``ctl/reset`` query: body poses by name and/or robot q; omitted ones keep the scene's."""

    KIND: ClassVar[str] = "ctl/reset"
    bodies: dict[str, BodyPose] = field(default_factory=dict)
    q: np.ndarray | None = None
    to_initial: bool = False
    start: int | None = None  # index of a start state the daemon was given (--start-from)

    def to_wire(self) -> dict:
        d: dict[str, Any] = {"bodies": {k: {"pos": np.asarray(b.pos, np.float64),
                                            "quat": np.asarray(b.quat, np.float64)}
                                        for k, b in self.bodies.items()},
                             "to_initial": self.to_initial}
        if self.q is not None:
            d["q"] = np.asarray(self.q, np.float64)
        if self.start is not None:
            d["start"] = int(self.start)
        return d

    @classmethod
    def parse(cls, d: dict) -> ResetRequest:
        raw = _get(d, "bodies", {})
        if not isinstance(raw, dict):
            raise ProtocolError("field 'bodies' must be a map of name -> {pos, quat}")
        bodies = {}
        for name, b in raw.items():
            if not isinstance(b, dict):
                raise ProtocolError(f"bodies.{name} must be a map with 'pos' and 'quat'")
            w = f"bodies.{name}: "
            bodies[str(name)] = BodyPose(_arr(b, "pos", (3,), where=w), _quat(b, "quat", where=w))
        q = None
        if d.get("q") is not None:
            q = _arr(d, "q", (DOF,))
            check_joint_limits(q)
        start = None
        if d.get("start") is not None:
            start = _int(d, "start", lo=0)
            if d.get("to_initial"):
                raise ProtocolError("ctl/reset: 'start' and 'to_initial' exclude each other")
        return cls(bodies, q, bool(d.get("to_initial", False)), start)


@dataclass
class ModeRequest(Message):
    """``ctl/mode`` query: switch between online (corrected) and offline."""

    KIND: ClassVar[str] = "ctl/mode"
    mode: str

    def to_wire(self) -> dict:
        return {"mode": self.mode}

    @classmethod
    def parse(cls, d: dict) -> ModeRequest:
        return cls(_str(d, "mode", choices=MODES))


@dataclass
class RecordRequest(Message):
    """``ctl/record`` query: start or stop an MCAP recording."""

    KIND: ClassVar[str] = "ctl/record"
    action: str  # "start" | "stop" | "status"
    path: str = ""
    note: str = ""
    success: bool | None = None
    with_frames: bool = False

    def to_wire(self) -> dict:
        return {"action": self.action, "path": self.path, "note": self.note,
                "success": self.success, "with_frames": self.with_frames}

    @classmethod
    def parse(cls, d: dict) -> RecordRequest:
        s = d.get("success")
        if s is not None and not isinstance(s, bool):
            raise ProtocolError("field 'success' must be true, false or nil")
        return cls(_str(d, "action", choices=("start", "stop", "status")), _str(d, "path", ""),
                   _str(d, "note", ""), s, bool(d.get("with_frames", False)))


def reply(ok: bool, **fields: Any) -> bytes:
    """Payload of a queryable's answer: ``{v, ok, reason?, ...}``."""
    return encode({"v": SCHEMA_VERSION, "ok": ok, **fields})


@dataclass
class JointState(Message):
    """``lab/robot/cmd`` and ``lab/robot/state``: joint positions and velocities of a robot."""

    KIND: ClassVar[str] = "joint_state"
    seq: int
    stamp: float
    q: np.ndarray
    dq: np.ndarray

    def to_wire(self) -> dict:
        return {"seq": self.seq, "stamp": self.stamp, "q": np.asarray(self.q, np.float64),
                "dq": np.asarray(self.dq, np.float64)}

    @classmethod
    def parse(cls, d: dict) -> JointState:
        return cls(_int(d, "seq", lo=0), _num(d, "stamp"), _arr(d, "q", (DOF,)),
                   _arr(d, "dq", (DOF,)))


@dataclass
class LabTruth(Message):
    """``lab/truth``: the stand-in world's ground truth (the twin never reads it)."""

    KIND: ClassVar[str] = "lab/truth"
    seq: int
    stamp: float
    sim_time: float
    q: np.ndarray
    bodies: BodyState

    def to_wire(self) -> dict:
        return {"seq": self.seq, "stamp": self.stamp, "sim_time": self.sim_time,
                "q": np.asarray(self.q, np.float64), "bodies": self.bodies.to_wire()}

    @classmethod
    def parse(cls, d: dict) -> LabTruth:
        return cls(_int(d, "seq", lo=0), _num(d, "stamp"), _num(d, "sim_time"),
                   _arr(d, "q", (DOF,)), BodyState.parse(_get(d, "bodies")))
