"""Protobuf schemas of a recording's channels, and the conversion of wire messages to them.

Foxglove and Rerun both decode protobuf channels from the schema stored in the file
(a ``FileDescriptorSet``); Rerun also maps the ``foxglove.*`` schemas to its own
archetypes (images, pinholes, transforms). JSON Schema channels Rerun does not decode,
so a recording is protobuf throughout:

* camera frames and renders: ``foxglove.RawImage`` (rgb8) or ``foxglove.CompressedImage``
  (jpeg), ``frame_id`` the camera name, with a ``realissim.FrameMeta`` on ``<topic>/meta``
  written just before each image (seq, sim time: what the foxglove schema has no field for);
* camera infos: ``foxglove.CameraCalibration``, after the wire ``CameraInfo`` on
  ``<topic>/meta``; body, end-effector and camera poses: ``foxglove.FrameTransforms``
  on ``tf`` (parent ``world``; derived, the project's reader skips them);
* everything else: a ``realissim.*`` message with ``timestamp`` (wall clock), ``sim_time``,
  the fields a plot wants, and ``wire``, the project's own msgpack payload, which is what
  the project's reader loads (so no field of the protocol is lost in translation).

The descriptors are built here with the protobuf runtime (no generated code, no .proto
files to ship) in a pool of their own, so other libraries' foxglove classes never clash.
"""

from __future__ import annotations

import json
import math
from typing import Any

import msgpack
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.message import DecodeError as ProtoDecodeError

from .poses import matrix_to_quat

ENCODING = "protobuf"
FORMAT_VERSION = 2  # 1: msgpack channels, sim-time log times; 2: this
WORLD_FRAME = "world"
TF_TOPIC = "tf"

_F = descriptor_pb2.FieldDescriptorProto
_TYPES = {"double": _F.TYPE_DOUBLE, "string": _F.TYPE_STRING, "bytes": _F.TYPE_BYTES,
          "bool": _F.TYPE_BOOL, "uint64": _F.TYPE_UINT64, "int64": _F.TYPE_INT64,
          "fixed32": _F.TYPE_FIXED32, "uint32": _F.TYPE_UINT32}
_TS = ".google.protobuf.Timestamp"
_TS_FILE = "google/protobuf/timestamp.proto"


class ProtoError(ValueError):
    """A record that does not decode with its channel's schema."""


def _message(fdp: descriptor_pb2.FileDescriptorProto, name: str, spec: list[tuple]) -> None:
    m = fdp.message_type.add(name=name)
    for fname, number, ftype, *rest in spec:
        repeated = bool(rest and rest[0] == "repeated")
        f = m.field.add(name=fname, number=number, json_name=fname,
                        label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)
        if ftype.startswith("."):
            f.type, f.type_name = _F.TYPE_MESSAGE, ftype
        else:
            f.type = _TYPES[ftype]


def _file(name: str, package: str, deps: list[str], messages: dict[str, list[tuple]]
          ) -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=name, package=package, syntax="proto3")
    fdp.dependency.extend(deps)
    for mname, spec in messages.items():
        _message(fdp, mname, spec)
    return fdp


_HEAD = [("timestamp", 1, _TS), ("sim_time", 2, "double")]
_WIRE = [("wire", 15, "bytes")]

# foxglove.* exactly as foxglove/schemas/proto/foxglove/*.proto numbers them
_FOXGLOVE = {
    "Vector3": ([], [("x", 1, "double"), ("y", 2, "double"), ("z", 3, "double")]),
    "Quaternion": ([], [("x", 1, "double"), ("y", 2, "double"), ("z", 3, "double"),
                        ("w", 4, "double")]),
    "FrameTransform": (["foxglove/Quaternion.proto", "foxglove/Vector3.proto", _TS_FILE], [
        ("timestamp", 1, _TS), ("parent_frame_id", 2, "string"), ("child_frame_id", 3, "string"),
        ("translation", 4, ".foxglove.Vector3"), ("rotation", 5, ".foxglove.Quaternion")]),
    "FrameTransforms": (["foxglove/FrameTransform.proto"], [
        ("transforms", 1, ".foxglove.FrameTransform", "repeated")]),
    "RawImage": ([_TS_FILE], [
        ("timestamp", 1, _TS), ("frame_id", 7, "string"), ("width", 2, "fixed32"),
        ("height", 3, "fixed32"), ("encoding", 4, "string"), ("step", 5, "fixed32"),
        ("data", 6, "bytes")]),
    "CompressedImage": ([_TS_FILE], [
        ("timestamp", 1, _TS), ("frame_id", 4, "string"), ("data", 2, "bytes"),
        ("format", 3, "string")]),
    "CameraCalibration": ([_TS_FILE], [
        ("timestamp", 1, _TS), ("frame_id", 9, "string"), ("width", 2, "fixed32"),
        ("height", 3, "fixed32"), ("distortion_model", 4, "string"),
        ("D", 5, "double", "repeated"), ("K", 6, "double", "repeated"),
        ("R", 7, "double", "repeated"), ("P", 8, "double", "repeated")]),
}

_REALISSIM = {
    "State": _HEAD + [
        ("seq", 3, "uint64"), ("mode", 4, "string"), ("q", 5, "double", "repeated"),
        ("qd", 6, "double", "repeated"), ("q_des", 7, "double", "repeated"),
        ("ee_pos", 8, "double", "repeated"), ("body_names", 9, "string", "repeated"),
        ("body_pos", 10, "double", "repeated"), ("body_quat_wxyz", 11, "double", "repeated"),
        ("traj_id", 12, "string"), ("traj_progress", 13, "double"), ("traj_done", 14, "bool"),
        ("wall_time", 16, "double")] + _WIRE,
    "Sync": _HEAD + [("seq", 3, "uint64"), ("period_ms", 4, "double"), ("tick_ms", 5, "double"),
                     ("overruns", 6, "uint64")] + _WIRE,
    "Trajectory": _HEAD + [("id", 3, "string"), ("horizon", 4, "double"),
                           ("waypoints", 5, "uint32"), ("state_seq", 6, "int64")] + _WIRE,
    "Event": _HEAD + [("kind", 3, "string"), ("reason", 4, "string"), ("source", 5, "string"),
                      ("level", 6, "string")] + _WIRE,
    "RobotMeasured": _HEAD + [("seq", 3, "uint64"), ("q", 4, "double", "repeated"),
                              ("dq", 5, "double", "repeated"), ("status", 6, "string"),
                              ("tracking_error", 7, "double")] + _WIRE,
    "SceneDescription": _HEAD + [("name", 3, "string"), ("hash", 4, "string"),
                                 ("scene_yaml", 5, "string")] + _WIRE,
    "Meta": _HEAD + [("json", 3, "string")] + _WIRE,
    "FrameMeta": _HEAD + [("seq", 3, "uint64"), ("state_seq", 4, "int64"), ("width", 5, "uint32"),
                          ("height", 6, "uint32"), ("encoding", 7, "string"),
                          ("stamp", 8, "double"), ("frame_sim_time", 9, "double")],
    "Message": _HEAD + _WIRE,
}


_Files = dict[str, descriptor_pb2.FileDescriptorProto]


def _build() -> tuple[descriptor_pool.DescriptorPool, _Files]:
    files: dict[str, descriptor_pb2.FileDescriptorProto] = {}
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    files[_TS_FILE] = ts
    for name, (deps, spec) in _FOXGLOVE.items():
        files[f"foxglove/{name}.proto"] = _file(f"foxglove/{name}.proto", "foxglove", deps,
                                                {name: spec})
    files["realissim/recording.proto"] = _file("realissim/recording.proto", "realissim",
                                               [_TS_FILE], _REALISSIM)
    pool = descriptor_pool.DescriptorPool()
    for fdp in files.values():  # in dependency order: each file's imports come before it
        pool.Add(fdp)
    return pool, files


_POOL, _FILES = _build()
_CLASSES: dict[str, Any] = {}
_SCHEMA_DATA: dict[str, bytes] = {}


def message_class(schema: str) -> Any:
    """The protobuf class of a schema name such as ``foxglove.RawImage``."""
    cls = _CLASSES.get(schema)
    if cls is None:
        try:
            desc = _POOL.FindMessageTypeByName(schema)
        except KeyError:
            raise ProtoError(f"unknown schema {schema!r}") from None
        cls = _CLASSES[schema] = message_factory.GetMessageClass(desc)
    return cls


def schema_data(schema: str) -> bytes:
    """The serialized ``FileDescriptorSet`` MCAP stores for ``schema`` (its file and imports)."""
    data = _SCHEMA_DATA.get(schema)
    if data is None:
        desc = message_class(schema).DESCRIPTOR
        fds = descriptor_pb2.FileDescriptorSet()
        seen: set[str] = set()

        def add(name: str) -> None:
            if name in seen:
                return
            seen.add(name)
            for dep in _FILES[name].dependency:
                add(dep)
            fds.file.append(_FILES[name])

        add(desc.file.name)
        data = _SCHEMA_DATA[schema] = fds.SerializeToString()
    return data


def parse(schema: str, data: bytes) -> Any:
    """Decode one record of a protobuf channel (:class:`ProtoError` if it does not decode)."""
    msg = message_class(schema)()
    try:
        msg.ParseFromString(data)
    except ProtoDecodeError as e:
        raise ProtoError(f"{schema}: {e}") from None
    return msg


# ---------------------------------------------------------------- wire -> protobuf
def _stamp(ts: Any, wall_ns: int) -> None:
    ts.seconds, ts.nanos = divmod(int(wall_ns), 1_000_000_000)


def _wall_ns(t: Any, default: int) -> int:
    try:
        t = float(t)
    except (TypeError, ValueError):
        return default
    return int(round(t * 1e9)) if math.isfinite(t) and t > 0 else default


def _unpack(payload: bytes) -> Any:
    """msgpack without the codec's array hook: arrays stay ``{__nd__, ...}`` maps until
    :func:`_arr` needs one (the hook's checks were done when the twin encoded them, and
    skipping them halves the writer thread's time per state)."""
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # msgpack raises several unrelated exception types
        return None


def _arr(v: Any) -> np.ndarray | None:
    """An encoded array map (or a list) as float64, None if it is neither."""
    if isinstance(v, dict) and v.get("__nd__") is True:
        try:
            return np.frombuffer(v["data"], np.dtype(v["dtype"])).reshape(v["shape"]).astype(
                np.float64, copy=False)
        except (KeyError, TypeError, ValueError):
            return None
    if isinstance(v, list | tuple):
        try:
            return np.asarray(v, np.float64)
        except (TypeError, ValueError):
            return None
    return None


def _floats(v: Any) -> list[float]:
    """An encoded array map (or a list) as a flat list of floats; [] if it is neither."""
    if isinstance(v, dict) and v.get("__nd__") is True:
        try:  # the wire's arrays are <f8 already: no reshape, no copy before tolist
            return np.frombuffer(v["data"], v["dtype"]).tolist()
        except (KeyError, TypeError, ValueError):
            return []
    a = _arr(v)
    return a.ravel().tolist() if a is not None else []


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict) and v.get("__nd__") is True:
        a = _arr(v)
        return a.tolist() if a is not None else None
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, bytes | bytearray):
        return f"<{len(v)} bytes>"
    return v


def _fill(msg: Any, d: dict, names: tuple[str, ...]) -> None:
    for n in names:
        v = d.get(n)
        if isinstance(v, str | bool | int | float):
            try:
                setattr(msg, n, v)
            except (TypeError, ValueError):
                pass  # out of the field's range (a negative seq): the wire copy still has it


# schemas whose typed fields are the wire map's own scalars, by the same names
_PLAIN = {name: tuple(f[0] for f in _REALISSIM[name.split(".")[1]]
                      if f[0] not in ("timestamp", "sim_time", "wire"))
          for name in ("realissim.Sync", "realissim.Event", "realissim.SceneDescription")}


_TOPIC_SCHEMA = {"state": "realissim.State", "sync": "realissim.Sync",
                 "cmd/trajectory": "realissim.Trajectory", "events": "realissim.Event",
                 "robot/measured": "realissim.RobotMeasured",
                 "scene/description": "realissim.SceneDescription"}


def realissim_schema(topic: str) -> str:
    """The ``realissim.*`` schema of a non-image topic."""
    if topic.startswith("meta/"):
        return "realissim.Meta"
    return _TOPIC_SCHEMA.get(topic, "realissim.Message")


def _is_image_topic(topic: str) -> bool:
    p = topic.split("/")
    return (len(p) == 3 and p[0] == "camera" and p[2] == "rgb") or (len(p) == 2
                                                                    and p[0] == "render")


def _is_info_topic(topic: str) -> bool:
    p = topic.split("/")
    return len(p) == 3 and p[0] == "camera" and p[2] == "info"


def _transform(tfs: Any, wall_ns: int, child: str, pos: Any, quat_wxyz: Any) -> None:
    t = tfs.transforms.add(parent_frame_id=WORLD_FRAME, child_frame_id=child)
    _stamp(t.timestamp, wall_ns)
    t.translation.x, t.translation.y, t.translation.z = pos
    w, t.rotation.x, t.rotation.y, t.rotation.z = quat_wxyz
    t.rotation.w = w


def to_records(topic: str, payload: bytes, sim_t: float, wall_ns: int
               ) -> list[tuple[str, str, bytes]]:
    """(topic, schema, protobuf bytes) records for one wire message, companions first.

    ``payload`` is the msgpack wire message; ``sim_t`` the twin's sim time (s) it is
    logged at. A payload that is not msgpack is kept whole in a ``realissim.Message``.
    """
    d = _unpack(payload)
    if isinstance(d, dict):
        try:
            return _typed_records(topic, payload, d, sim_t, wall_ns)
        except (TypeError, ValueError, AttributeError, KeyError, OverflowError):
            pass  # a field of an odd type: keep the message, without the typed view
    msg = message_class("realissim.Message")(sim_time=sim_t, wire=payload)
    _stamp(msg.timestamp, wall_ns)
    return [(topic, "realissim.Message", msg.SerializeToString())]


def _typed_records(topic: str, payload: bytes, d: dict, sim_t: float, wall_ns: int
                   ) -> list[tuple[str, str, bytes]]:
    if _is_image_topic(topic) and isinstance(d.get("data"), bytes | bytearray):
        return _image_records(topic, d, sim_t, wall_ns)
    if _is_info_topic(topic) and "K" in d:
        return _info_records(topic, payload, d, sim_t, wall_ns)
    schema = realissim_schema(topic)
    msg = message_class(schema)(sim_time=sim_t, wire=payload)
    _stamp(msg.timestamp, wall_ns)
    out_extra: list[tuple[str, str, bytes]] = []
    if schema == "realissim.State":
        b = d.get("bodies") or {}
        tr = d.get("traj") or {}
        msg.seq, msg.mode = int(d.get("seq", 0)), str(d.get("mode", ""))
        msg.wall_time = float(d.get("wall_time", 0.0))
        ee = _floats(d.get("ee_pos"))
        msg.q.extend(_floats(d.get("q")))
        msg.qd.extend(_floats(d.get("qd")))
        msg.q_des.extend(_floats(d.get("q_des")))
        msg.ee_pos.extend(ee)
        names = [str(n) for n in b.get("names", [])]
        pos, quat = _floats(b.get("pos")), _floats(b.get("quat"))
        msg.body_names.extend(names)
        msg.body_pos.extend(pos)
        msg.body_quat_wxyz.extend(quat)
        msg.traj_id = str(tr.get("id", ""))
        msg.traj_progress = float(tr.get("progress", 0.0))
        msg.traj_done = bool(tr.get("done", True))
        tfs = message_class("foxglove.FrameTransforms")()
        ts_ns = _wall_ns(d.get("wall_time"), wall_ns)
        if len(pos) == 3 * len(names) and len(quat) == 4 * len(names):
            for i, n in enumerate(names):
                _transform(tfs, ts_ns, n, pos[3 * i:3 * i + 3], quat[4 * i:4 * i + 4])
        if len(ee) == 3:
            _transform(tfs, ts_ns, "ee", ee, (1.0, 0.0, 0.0, 0.0))
        out_extra.append((TF_TOPIC, "foxglove.FrameTransforms", tfs.SerializeToString()))
    elif schema == "realissim.Trajectory":
        w = _arr(d.get("waypoints"))
        msg.waypoints = int(w.shape[0]) if w is not None and w.ndim == 2 else 0
        _fill(msg, d, ("id", "horizon", "state_seq"))
    elif schema == "realissim.RobotMeasured":
        _fill(msg, d, ("seq", "status", "tracking_error"))
        msg.q.extend(_floats(d.get("q")))
        msg.dq.extend(_floats(d.get("dq")))
    elif schema == "realissim.Meta":
        msg.json = json.dumps(_jsonable({k: v for k, v in d.items() if k != "v"}))
    elif schema in _PLAIN:
        _fill(msg, d, _PLAIN[schema])
    return [(topic, schema, msg.SerializeToString()), *out_extra]


def companion_topic(topic: str) -> str:
    """Topic of the ``realissim.*`` records written just before each record of a foxglove
    topic: ``FrameMeta`` for images, the wire ``CameraInfo`` for calibrations."""
    return f"{topic}/meta"


def has_companion(topic: str) -> bool:
    """Whether ``topic``'s records are foxglove ones that follow a companion record."""
    return _is_image_topic(topic) or _is_info_topic(topic)


def _image_records(topic: str, d: dict, sim_t: float, wall_ns: int
                   ) -> list[tuple[str, str, bytes]]:
    cam = topic.split("/")[1]
    enc = str(d.get("encoding", "rgb8"))
    w, h = int(d.get("width", 0)), int(d.get("height", 0))
    ts_ns = _wall_ns(d.get("stamp"), wall_ns)
    meta = message_class("realissim.FrameMeta")(
        sim_time=sim_t, seq=max(0, int(d.get("seq", 0))), state_seq=int(d.get("state_seq", -1)),
        width=max(0, w), height=max(0, h), encoding=enc, stamp=float(d.get("stamp", 0.0)),
        frame_sim_time=float(d.get("sim_time", -1.0)))
    _stamp(meta.timestamp, ts_ns)
    if enc == "rgb8":
        img = message_class("foxglove.RawImage")(frame_id=cam, width=w, height=h,
                                                   encoding="rgb8", step=3 * w,
                                                   data=bytes(d["data"]))
        schema = "foxglove.RawImage"
    else:
        img = message_class("foxglove.CompressedImage")(frame_id=cam, data=bytes(d["data"]),
                                                          format=enc)
        schema = "foxglove.CompressedImage"
    _stamp(img.timestamp, ts_ns)
    return [(companion_topic(topic), "realissim.FrameMeta", meta.SerializeToString()),
            (topic, schema, img.SerializeToString())]


def _info_records(topic: str, payload: bytes, d: dict, sim_t: float, wall_ns: int
                  ) -> list[tuple[str, str, bytes]]:
    cam = topic.split("/")[1]
    meta = message_class("realissim.Message")(sim_time=sim_t, wire=payload)
    _stamp(meta.timestamp, wall_ns)
    K = _arr(d["K"])
    if K is None or K.size != 9:
        return [(topic, "realissim.Message", meta.SerializeToString())]
    K = K.reshape(3, 3)
    cal = message_class("foxglove.CameraCalibration")(
        frame_id=cam, width=int(d.get("width", 0)), height=int(d.get("height", 0)),
        distortion_model="plumb_bob")
    _stamp(cal.timestamp, wall_ns)
    cal.D.extend([0.0] * 5)  # CameraInfo carries no distortion: the images are ideal pinholes
    cal.K.extend(K.ravel().tolist())
    cal.R.extend(np.eye(3).ravel().tolist())
    cal.P.extend(np.column_stack([K, np.zeros(3)]).ravel().tolist())
    out = [(companion_topic(topic), "realissim.Message", meta.SerializeToString()),
           (topic, "foxglove.CameraCalibration", cal.SerializeToString())]
    T = _arr(d.get("T_world_cam"))
    if T is not None and T.size == 16:
        T = T.reshape(4, 4)
        tfs = message_class("foxglove.FrameTransforms")()
        _transform(tfs, wall_ns, cam, T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist())
        out.append((TF_TOPIC, "foxglove.FrameTransforms", tfs.SerializeToString()))
    return out
