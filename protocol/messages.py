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
from .strict import Fields, is_int, show, to_array

MODES = ("online", "offline")
MAX_IMAGE_SIDE = 16384  # pixels: larger frames or calibrations are refused
LEVELS = ("debug", "info", "warning", "error")
# Joint targets may sit this far outside the datasheet limits (numerical slack
# for targets computed by IK right at a limit); anything further is rejected.
Q_TOLERANCE = 1e-3
MAX_WAYPOINTS = 1024
MAX_HORIZON_S = 60.0


class ProtocolError(ValueError):
    """A message that breaks the protocol; ``str(err)`` is the reason sent on ``events``."""


# ---------------------------------------------------------------- field checks
def fields(d: Any, path: str = "") -> Fields:
    """A strict reader of a decoded map whose errors are ProtocolErrors naming the field."""
    return Fields(d, path, ProtocolError, root="payload", quote=True)


def as_array(v: Any, name: str, shape: tuple, finite: bool = True, where: str = "") -> np.ndarray:
    """Coerce a wire value (ndarray map or nested list) to float64 of ``shape`` (-1 = any)."""
    return to_array(v, f"{where}field '{name}'", shape, ProtocolError, finite)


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


def _quat(f: Fields, name: str) -> np.ndarray:
    try:
        return quat_normalize(f.array(name, 4), 1e-6)
    except ProtocolError:
        raise
    except ValueError:
        f.fail(name, "is a zero quaternion")
        raise  # unreachable: fail raises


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
        # an array, True or 1.0 is not the version 1 (and an array must not reach `!=`)
        if not is_int(v):
            raise ProtocolError(f"{cls.KIND}: schema version field 'v' must be an integer, "
                                f"got {show(v)}")
        if v != SCHEMA_VERSION:
            raise ProtocolError(
                f"{cls.KIND}: unsupported schema version v={int(v)} "
                f"(this twin speaks v={SCHEMA_VERSION})"
            )
        try:
            return cls.parse(d)
        except ProtocolError as e:
            raise ProtocolError(f"{cls.KIND}: {e}") from None
        except Exception as e:  # a check we missed must still be a rejection, not a traceback
            raise ProtocolError(f"{cls.KIND}: malformed message "
                                f"({type(e).__name__}: {str(e)[:120]})") from None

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
        f = fields(d)
        w = f.array("waypoints", (-1, DOF + 1))
        if not 1 <= w.shape[0] <= MAX_WAYPOINTS:
            raise ProtocolError(
                f"field 'waypoints' must have 1..{MAX_WAYPOINTS} rows, got {w.shape[0]}")
        check_joint_limits(w[:, :DOF], "waypoints")
        p = w[:, DOF]
        if p.min() < -1e-6 or p.max() > 1 + 1e-6:
            raise ProtocolError("field 'waypoints' progress column must lie in [0, 1]")
        horizon = f.num("horizon", 1.0, lo=1e-3, hi=MAX_HORIZON_S)
        return cls(w, horizon, f.int("state_seq", -1), f.str("id", ""))


def skip_due(waypoints: np.ndarray, horizon: float, elapsed_s: float
             ) -> tuple[np.ndarray, float]:
    """A chunk (..., m, 8) over ``horizon`` s that reaches the twin ``elapsed_s`` after the
    state it was planned from: the waypoints not yet due (at least the last) and the
    horizon they span, so the twin, which starts a chunk when it arrives, keeps its timing."""
    w = np.asarray(waypoints)
    m = w.shape[-2]
    skip = min(int(round(elapsed_s / (horizon / m))), m - 1)
    return w[..., skip:, :], horizon * (m - skip) / m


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
    def parse(cls, d: Any, path: str = "bodies") -> BodyState:
        f = fields(d, path)
        names = f.list("names")
        if not all(isinstance(n, str) for n in names):
            f.fail("names", "must be a list of strings")
        n = len(names)
        return cls(names, f.array("pos", (n, 3)), f.array("quat", (n, 4)),
                   f.array("linvel", (n, 3)), f.array("angvel", (n, 3)))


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
        f = fields(d)
        t = f.sub("traj", {})
        return cls(f.int("seq", lo=0), f.num("sim_time"), f.num("wall_time"),
                   f.str("mode", choices=MODES), f.array("q", DOF), f.array("qd", DOF),
                   f.array("q_des", DOF), BodyState.parse(f.get("bodies")),
                   f.array("ee_pos", 3, np.zeros(3)), t.str("id", ""),
                   t.int("index", -1), t.num("progress", 0.0), t.bool("done", True))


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
        f = fields(d)
        q = f.array("q", DOF)
        check_joint_limits(q)
        return cls(f.int("seq", lo=0), f.num("stamp"), f.num("sim_time", 0.0), q,
                   f.str("mode", "online", choices=MODES))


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
        f = fields(d)
        detail = d.get("detail", {})
        return cls(f.str("kind"), f.str("reason"), f.str("source", ""),
                   f.str("level", "info", choices=LEVELS),
                   f.num("stamp", 0.0), detail if isinstance(detail, dict) else {})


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
        f = fields(d)
        ph, wr = f.sub("phases_ms", {}), f.sub("wrenches", {})
        return cls(f.int("seq", lo=0), f.num("stamp"), f.num("period_ms"),
                   f.num("tick_ms"), {str(k): ph.num(k) for k in list(ph.d)},
                   f.int("overruns", lo=0), f.map("cameras", {}),
                   {str(k): wr.array(k, 6) for k in list(wr.d)})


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
        f = fields(d)
        w = f.int("width", lo=1)
        h = f.int("height", lo=1)
        enc = f.str("encoding", "rgb8", choices=ENCODINGS)
        data = f.get("data")
        if not isinstance(data, bytes | bytearray):
            raise ProtocolError("field 'data' must be bytes")
        if enc == "rgb8" and len(data) != w * h * 3:
            raise ProtocolError(
                f"field 'data' has {len(data)} bytes, rgb8 {w}x{h} needs {w * h * 3}")
        return cls(f.int("seq", lo=0), f.num("stamp"), w, h, bytes(data), enc,
                   f.num("sim_time", -1.0), f.int("state_seq", -1))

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
        f = fields(d)
        width, height = f.int("width", lo=1), f.int("height", lo=1)
        if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
            raise ProtocolError(f"camera/info: {width}x{height} is larger than "
                                f"{MAX_IMAGE_SIDE} pixels a side")
        K = f.array("K", (3, 3))
        if not (0 < K[0, 0] < 1e6 and 0 < K[1, 1] < 1e6):
            raise ProtocolError("field 'K' must have positive focal lengths below 1e6 px")
        if abs(K[0, 1]) > 1e4 or np.abs(K[:2, 2]).max() > 10 * max(width, height) or \
                np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9 or K[1, 0] != 0.0:
            raise ProtocolError("field 'K' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with "
                                "the principal point near the image")
        T = f.array("T_world_cam", (4, 4))
        if np.abs(T).max() > 1e3 or np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
            raise ProtocolError("field 'T_world_cam' must be a rigid transform (last row "
                                "0 0 0 1, translation within 1 km)")
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise ProtocolError("field 'T_world_cam' rotation is not a proper orthonormal one")
        return cls(width, height, K, T)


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
        f = fields(d)
        return cls(f.int("seq", lo=0), f.num("stamp"), f.array("q", DOF),
                   f.array("dq", DOF), f.str("status"), f.num("tracking_error", lo=0),
                   f.int("twin_seq", -1))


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
        f = fields(d)
        raw = f.sub("bodies", {})
        bodies = {}
        for name in list(raw.d):
            b = raw.sub(name)
            bodies[str(name)] = BodyPose(b.array("pos", 3), _quat(b, "quat"))
        q = None
        if f.get("q", None) is not None:
            q = f.array("q", DOF)
            check_joint_limits(q)
        start = None
        if f.get("start", None) is not None:
            start = f.int("start", lo=0)
            if f.get("to_initial", False):
                f.fail("start", "and 'to_initial' exclude each other")
        return cls(bodies, q, f.bool("to_initial", False), start)


@dataclass
class ModeRequest(Message):
    """``ctl/mode`` query: switch between online (corrected) and offline."""

    KIND: ClassVar[str] = "ctl/mode"
    mode: str

    def to_wire(self) -> dict:
        return {"mode": self.mode}

    @classmethod
    def parse(cls, d: dict) -> ModeRequest:
        return cls(fields(d).str("mode", choices=MODES))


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
        f = fields(d)
        return cls(f.str("action", choices=("start", "stop", "status")), f.str("path", ""),
                   f.str("note", ""), f.opt_bool("success"), f.bool("with_frames", False))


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
        f = fields(d)
        return cls(f.int("seq", lo=0), f.num("stamp"), f.array("q", DOF), f.array("dq", DOF))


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
        f = fields(d)
        return cls(f.int("seq", lo=0), f.num("stamp"), f.num("sim_time"),
                   f.array("q", DOF), BodyState.parse(f.get("bodies")))
