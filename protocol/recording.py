"""The recording format (MCAP topics, schema names) and the reader of recordings.

A recording is part of the contract: ``twind``'s recorder writes it, training code,
the dashboard and the replay grabber read it, none of them needs the daemon.

File layout (format 2, since issue 13; every channel protobuf with its schema in the
file, see :mod:`realissim.protocol.mcap_proto`):

* at the start: ``meta/start`` (scene hash, twind version, the caller's metadata),
  ``scene/description`` (a :class:`~realissim.protocol.scene.SceneDescription`) and
  ``scene/gaussians`` when given; recordings made before the description existed hold
  ``scene/source`` (the YAML) and ``scene/static`` instead, and still load;
* ``state`` every tick (``realissim.State``; its poses again as ``foxglove.FrameTransforms``
  on ``tf``), ``sync``, ``cmd/trajectory``, ``events``, ``robot/measured``, optionally
  ``camera/<name>/rgb`` and ``render/<name>`` (``foxglove.RawImage`` or
  ``CompressedImage``, each after its ``<topic>/meta``) and ``camera/<name>/info``
  (``foxglove.CameraCalibration``);
* at the end: ``meta/end`` (success, note, counts) and an MCAP metadata record
  ``realissim`` holding the start and end fields as strings.

``log_time`` and ``publish_time`` are the wall clock; the twin's sim time is the
``sim_time`` field of each record. Format 1 files (msgpack channels, ``log_time`` =
sim time) still load: the reader goes by each channel's ``message_encoding``.

Files are read linearly with mcap's ``StreamReader`` (``emit_chunks=True`` so each
chunk is checked on its own, ``record_size_limit`` so a garbled length cannot ask
for gigabytes), never through the summary section: a file whose writer was killed
has no summary and ends inside a record, and every chunk before that point is
still read. A chunk whose CRC fails or whose bytes run out ends the read there;
``Recording.complete`` says whether the writer closed the file, ``error`` why the
read stopped early.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from . import mcap_proto
from .codec import DecodeError, decode
from .keys import check_name
from .limits import DOF
from .messages import CameraFrame, ProtocolError, State, Sync, Trajectory
from .scene import SceneDescription

# MCAP topics (they mirror the Zenoh key suffixes under rs/<twin>/)
TOPIC_META_START = "meta/start"
TOPIC_META_END = "meta/end"
TOPIC_SCENE = "scene/description"
TOPIC_SCENE_GAUSSIANS = "scene/gaussians"
TOPIC_STATE = "state"
TOPIC_SYNC = "sync"
TOPIC_COMMAND = "cmd/trajectory"
TOPIC_MEASURED = "robot/measured"
TOPIC_EVENTS = "events"
# written by recorders before SceneDescription; read, never written
LEGACY_TOPIC_SCENE_SOURCE = "scene/source"
LEGACY_TOPIC_SCENE_STATIC = "scene/static"
METADATA_NAME = "realissim"
MESSAGE_ENCODING = mcap_proto.ENCODING
LEGACY_MESSAGE_ENCODING = "msgpack"  # format 1: the wire payload as it is
PROFILE = "realissim"


class RecordingError(ValueError):
    """A recording that cannot be written or read; the message names the problem."""


def camera_topic(cam: str) -> str:
    """MCAP topic of a real camera's frames."""
    return f"camera/{check_name(cam, 'camera')}/rgb"


def camera_info_topic(cam: str) -> str:
    """MCAP topic of a camera's calibration (``camera/<cam>/info``)."""
    return f"camera/{check_name(cam, 'camera')}/info"


def render_topic(cam: str) -> str:
    """MCAP topic of the twin's render of a camera."""
    return f"render/{check_name(cam, 'camera')}"


def schema_name(topic: str) -> str:
    """Schema of ``topic``'s main records (images: ``foxglove.RawImage`` for rgb8 frames)."""
    if _is_frame_topic(topic):
        return "foxglove.RawImage"
    if topic.startswith("camera/") and topic.endswith("/info"):
        return "foxglove.CameraCalibration"
    if topic == "tf":
        return "foxglove.FrameTransforms"
    if topic.endswith("/meta") and _is_frame_topic(topic[:-5]):
        return "realissim.FrameMeta"
    return mcap_proto.realissim_schema(topic)


log = logging.getLogger("realissim.recording")
RECORD_SIZE_LIMIT = 1 << 30  # no record we write comes near this; bigger means garbage
_MAGIC_SIZE = 8
_RECORD_HEADER = 9  # opcode (1) + length (8)


# ---------------------------------------------------------------- low level
@dataclass
class ScanInfo:
    """What a linear read found: whether the writer finished and where reading stopped."""

    complete: bool = False  # the footer was reached: the writer closed the file
    valid_bytes: int = 0  # bytes up to the end of the last record read whole
    file_bytes: int = 0
    error: str = ""  # why the read stopped before the end of the file ('' if it did not)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # MCAP metadata records


@dataclass(frozen=True)
class RawMessage:
    """One MCAP message with its topic; ``data`` is the project's wire payload.

    For a protobuf ``realissim.*`` record ``data`` is its ``wire`` field, for a
    ``foxglove.*`` one the record itself, for a format 1 (msgpack) file the record.
    ``log_time`` is what the file holds: wall clock ns (format 2) or sim time ns (1).
    """

    topic: str
    log_time: int
    publish_time: int
    sequence: int
    record: bytes
    chunk_offset: int  # file offset of the chunk record holding it, -1 if not in a chunk
    index: int  # position of the record inside its chunk
    schema: str = ""
    encoding: str = LEGACY_MESSAGE_ENCODING
    companion: RawMessage | None = None  # format 2 images, infos: the realissim record before

    @cached_property
    def _proto(self) -> Any:
        try:
            return mcap_proto.parse(self.schema, self.record)
        except mcap_proto.ProtoError as e:
            raise ProtocolError(f"{self.topic}: {e}") from None

    @property
    def protobuf(self) -> bool:
        """Whether the record is protobuf (format 2) rather than msgpack (format 1)."""
        return self.encoding == mcap_proto.ENCODING

    @cached_property
    def data(self) -> bytes:
        """The wire payload (msgpack) the protocol's ``decode`` reads."""
        if not self.protobuf:
            return self.record
        if self.schema.startswith("realissim."):
            return self._proto.wire
        c = self.companion
        if c is not None and c.schema == "realissim.FrameMeta":
            try:
                return _frame_from_proto(c._proto, self.record).encode()
            except mcap_proto.ProtoError as e:
                raise ProtocolError(f"{self.topic}: {e}") from None
        if c is not None:
            return c.data
        return self.record  # a foxglove record without its companion: as it is

    @property
    def t(self) -> float:
        """Sim time in seconds (the record's ``sim_time``, or a format 1 log time)."""
        if not self.protobuf:
            return self.log_time * 1e-9
        if self.schema.startswith("realissim."):
            return float(self._proto.sim_time)
        return self.companion.t if self.companion is not None else math.nan


def _records(f: Any, info: ScanInfo) -> Iterator[tuple[int, int, Any]]:
    """(chunk offset, index, record) for every record read whole; stops at the first bad one."""
    reader = StreamReader(f, emit_chunks=True, record_size_limit=RECORD_SIZE_LIMIT)
    records = reader.records
    start = _MAGIC_SIZE
    while True:
        try:
            rec = next(records)
        except StopIteration:  # footer and trailing magic read: the file is whole
            info.valid_bytes = f.tell()
            return
        except Exception as e:  # EndOfFile, struct.error, bad magic, oversize record...
            info.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            return
        end = f.tell()  # the reader has consumed exactly this record (and its padding)
        if isinstance(rec, Chunk):
            try:
                inner = breakup_chunk(rec, validate_crc=True)
            except Exception as e:  # truncated or corrupt chunk: keep what came before
                info.error = f"chunk at byte {start}: {type(e).__name__}: {e}"
                return
            for i, r in enumerate(inner):
                yield start, i, r
        else:
            if isinstance(rec, Metadata):
                info.metadata[rec.name] = dict(rec.metadata)
            if isinstance(rec, Footer):
                info.complete = True
            yield -1, -1, rec
        info.valid_bytes = end
        start = end


def iter_messages(path: str | Path, topics: Callable[[str], bool] | Sequence[str] | None = None,
                  info: ScanInfo | None = None, derived: bool = False) -> Iterator[RawMessage]:
    """Every message of a recording in file order, also from a truncated file.

    ``topics`` filters by a list of topic names or a predicate; pass a
    :class:`ScanInfo` to learn whether the file was complete. In a format 2 file an
    image or calibration comes with its companion record attached (so ``data`` is
    the wire message), and the records other tools want (``tf``, the companions
    themselves) are left out unless ``derived``.
    """
    path = Path(path)
    info = info if info is not None else ScanInfo()
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording file")
    info.file_bytes = path.stat().st_size
    if info.file_bytes < _MAGIC_SIZE:
        raise RecordingError(f"{path}: {info.file_bytes} bytes, not an MCAP file (killed "
                             "before the header was written?)")
    if topics is None:
        want: Callable[[str], bool] = lambda t: True  # noqa: E731
    elif callable(topics):
        want = topics
    else:
        names = set(topics)
        want = names.__contains__
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str, str]] = {}
    pending: dict[str, RawMessage] = {}  # image/info topic -> its companion, until it comes
    n = 0
    with open(path, "rb") as f:
        for offset, index, rec in _records(f, info):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                if rec.message_encoding not in (mcap_proto.ENCODING, LEGACY_MESSAGE_ENCODING):
                    raise RecordingError(
                        f"{path}: channel {rec.topic!r} has message encoding "
                        f"{rec.message_encoding!r}; a realissim recording has "
                        f"{mcap_proto.ENCODING!r} (format {mcap_proto.FORMAT_VERSION}) or "
                        f"{LEGACY_MESSAGE_ENCODING!r} (format 1)")
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""),
                                    rec.message_encoding)
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    continue  # a message before its channel: not something we write
                n += 1
                topic, schema, encoding = ch
                companion = None
                if encoding == mcap_proto.ENCODING:
                    base = topic[:-5] if topic.endswith("/meta") else ""
                    if base and mcap_proto.has_companion(base):
                        pending[base] = RawMessage(topic, rec.log_time, rec.publish_time,
                                                   rec.sequence, rec.data, offset, index,
                                                   schema, encoding)
                        if not (derived and want(topic)):
                            continue
                    elif mcap_proto.has_companion(topic):
                        companion = pending.pop(topic, None)
                    elif topic == mcap_proto.TF_TOPIC and not derived:
                        continue
                if want(topic):
                    yield RawMessage(topic, rec.log_time, rec.publish_time, rec.sequence,
                                     rec.data, offset, index, schema, encoding, companion)
    if info.error and info.valid_bytes <= _MAGIC_SIZE and n == 0:
        raise RecordingError(f"{path}: not a readable MCAP file ({info.error})")


def read_message(path: str | Path, chunk_offset: int, index: int) -> bytes:
    """Payload of the message at ``index`` in the chunk record at ``chunk_offset``."""
    with open(path, "rb") as f:
        f.seek(chunk_offset + _RECORD_HEADER)
        recs = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
    rec = recs[index]
    if not isinstance(rec, Message):
        raise RecordingError(f"{path}: record {index} of chunk {chunk_offset} is not a message")
    return rec.data


# ---------------------------------------------------------------- typed view
class FrameSeq(Sequence[CameraFrame]):
    """One camera's frames in a recording, read from the file only when indexed."""

    def __init__(self, path: Path, topic: str, t: np.ndarray, locs: list[tuple[int, int]],
                 metas: list | None = None):
        self.path, self.topic, self.t = path, topic, t
        self._locs = locs
        self._metas = metas  # format 2: the realissim.FrameMeta of each image, in order
        self._cache: tuple[int, list] | None = None

    def __len__(self) -> int:
        return len(self._locs)

    def __getitem__(self, i: int) -> CameraFrame:  # type: ignore[override]
        if not isinstance(i, int | np.integer):
            raise TypeError("frames are indexed one at a time")
        off, idx = self._locs[int(i)]
        if self._cache is None or self._cache[0] != off:
            with open(self.path, "rb") as f:
                f.seek(off + _RECORD_HEADER)
                self._cache = (off, breakup_chunk(Chunk.read(ReadDataStream(f)),
                                                  validate_crc=True))
        data = self._cache[1][idx].data
        try:
            if self._metas is None:
                return CameraFrame.decode(data)
            return _frame_from_proto(self._metas[int(i)], data)
        except (ProtocolError, mcap_proto.ProtoError) as e:
            raise RecordingError(f"{self.path}: {self.topic} frame {i}: {e}") from None

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as an (H, W, 3) uint8 RGB array."""
        return self[i].image()

    def nearest(self, t: float) -> int:
        """Index of the frame logged closest to sim time ``t``."""
        if not len(self):
            raise IndexError(f"{self.topic}: no frames")
        return int(np.argmin(np.abs(self.t - t)))


@dataclass(frozen=True)
class Run:
    """A stretch of consecutive ticks: indices [start, stop) with no gap in seq or time."""

    start: int
    stop: int
    t0: float
    t1: float

    @property
    def ticks(self) -> int:
        return self.stop - self.start

    @property
    def duration(self) -> float:
        """Sim time spanned, first to last state (s)."""
        return self.t1 - self.t0


@dataclass(frozen=True)
class Command:
    """A trajectory the twin accepted, at the sim time it was recorded."""

    t: float
    traj: Trajectory


@dataclass
class SyncSeries:
    """``sync`` messages as arrays; per-camera fields and per-body wrenches by name."""

    t: np.ndarray
    seq: np.ndarray
    tick_ms: np.ndarray
    period_ms: np.ndarray
    overruns: np.ndarray
    phases_ms: dict[str, np.ndarray]
    cameras: dict[str, dict[str, np.ndarray]]  # cam -> numeric field -> (Ts,), NaN if absent
    wrenches: dict[str, np.ndarray]  # body -> (Ts, 6), NaN if absent


@dataclass
class Recording:
    """One recording as arrays over its T states (sim time order as written)."""

    path: Path
    scene_yaml: str
    scene_hash: str
    scene: SceneDescription  # the recorded scene
    metadata: dict  # meta/start fields, then meta/end's (success, note, counts) if present
    complete: bool  # the writer closed the file
    error: str  # why the read stopped early ('' if it did not)
    t: np.ndarray  # (T,) sim time, s
    wall_time: np.ndarray  # (T,)
    seq: np.ndarray  # (T,) int64
    mode: np.ndarray  # (T,) str
    q: np.ndarray  # (T, 7)
    qd: np.ndarray  # (T, 7)
    q_des: np.ndarray  # (T, 7)
    body_names: list[str]
    body_pos: np.ndarray  # (T, B, 3)
    body_quat: np.ndarray  # (T, B, 4) w x y z
    body_linvel: np.ndarray  # (T, B, 3)
    body_angvel: np.ndarray  # (T, B, 3)
    ee_pos: np.ndarray  # (T, 3)
    traj_id: np.ndarray  # (T,) str
    traj_index: np.ndarray  # (T,) int64
    traj_progress: np.ndarray  # (T,)
    traj_done: np.ndarray  # (T,) bool
    commands: list[Command]
    sync: SyncSeries
    frames: dict[str, FrameSeq]  # real cameras, by name
    renders: dict[str, FrameSeq]  # the twin's renders, by camera name
    gaussians: dict | None
    invalid: int  # messages skipped because they failed validation
    runs: list[Run]

    def __len__(self) -> int:
        return len(self.t)

    @property
    def rate(self) -> float:
        """Tick rate of the scene (Hz)."""
        return float(self.scene.rate)

    @property
    def success(self) -> bool | None:
        """The operator's verdict given at close (None if unknown or truncated)."""
        return self.metadata.get("success")

    @property
    def duration(self) -> float:
        """Sim time from the first to the last state (s)."""
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0

    def longest_run(self) -> Run | None:
        """The longest contiguous run of ticks, or None without states."""
        return max(self.runs, key=lambda r: r.ticks, default=None)


def find_runs(seq: np.ndarray, t: np.ndarray, rate: float, tol: float = 0.25) -> list[Run]:
    """Contiguous runs: seq steps by 1 and sim time by 1/rate (within ``tol`` of a period)."""
    if len(seq) == 0:
        return []
    period = 1.0 / rate
    ok = (np.diff(seq) == 1) & (np.abs(np.diff(t) - period) <= tol * period)
    breaks = np.flatnonzero(~ok) + 1
    edges = [0, *breaks.tolist(), len(seq)]
    return [Run(a, b, float(t[a]), float(t[b - 1])) for a, b in zip(edges[:-1], edges[1:])]


def _stack(rows: list, shape: tuple, dtype: Any = np.float64) -> np.ndarray:
    return np.array(rows, dtype=dtype) if rows else np.zeros((0, *shape), dtype)


def _sync_series(msgs: list[tuple[float, Sync]]) -> SyncSeries:
    phases = sorted({k for _, s in msgs for k in s.phases_ms})
    cams = sorted({k for _, s in msgs for k in s.cameras})
    bodies = sorted({k for _, s in msgs for k in s.wrenches})
    n = len(msgs)
    cam_fields: dict[str, dict[str, np.ndarray]] = {}
    for c in cams:
        names = sorted({k for _, s in msgs for k, v in s.cameras.get(c, {}).items()
                        if isinstance(v, int | float) and not isinstance(v, bool)})
        cam_fields[c] = {k: np.full(n, np.nan) for k in names}
    wrenches = {b: np.full((n, 6), np.nan) for b in bodies}
    ph = {k: np.full(n, np.nan) for k in phases}
    for i, (_, s) in enumerate(msgs):
        for k, v in s.phases_ms.items():
            ph[k][i] = v
        for c, d in s.cameras.items():
            for k, arr in cam_fields[c].items():
                v = d.get(k) if isinstance(d, dict) else None
                if isinstance(v, int | float) and not isinstance(v, bool):
                    arr[i] = v
        for b, w in s.wrenches.items():
            wrenches[b][i] = w
    return SyncSeries(t=np.array([t for t, _ in msgs]), seq=np.array([s.seq for _, s in msgs],
                                                                      np.int64),
                      tick_ms=np.array([s.tick_ms for _, s in msgs]),
                      period_ms=np.array([s.period_ms for _, s in msgs]),
                      overruns=np.array([s.overruns for _, s in msgs], np.int64),
                      phases_ms=ph, cameras=cam_fields, wrenches=wrenches)


def _is_frame_topic(topic: str) -> bool:
    parts = topic.split("/")
    return (len(parts) == 3 and parts[0] == "camera" and parts[2] == "rgb") or (
        len(parts) == 2 and parts[0] == "render")


def _frame_from_proto(meta: Any, data: bytes) -> CameraFrame:
    """A CameraFrame from a foxglove image record and the FrameMeta written before it."""
    schema = "foxglove.RawImage" if meta.encoding == "rgb8" else "foxglove.CompressedImage"
    img = mcap_proto.parse(schema, data)
    return CameraFrame.parse({
        "seq": int(meta.seq), "stamp": float(meta.stamp), "width": int(meta.width),
        "height": int(meta.height), "encoding": meta.encoding, "data": bytes(img.data),
        "sim_time": float(meta.frame_sim_time), "state_seq": int(meta.state_seq)})


def _decode_map(m: RawMessage, path: Path) -> dict:
    try:
        d = decode(m.data)
    except DecodeError as e:
        raise RecordingError(f"{path}: {m.topic}: {e}") from None
    if not isinstance(d, dict):
        raise RecordingError(f"{path}: {m.topic}: payload is not a map")
    return d


def _scene(m: RawMessage, path: Path) -> SceneDescription:
    try:
        return SceneDescription.decode(m.data)
    except ProtocolError as e:
        raise RecordingError(f"{path}: {m.topic}: {e}") from None


def load_recording(path: str | Path, tol: float = 0.25) -> Recording:
    """Read one recording into arrays; a truncated file yields every complete chunk.

    Raises :class:`RecordingError` for a file that is not a realissim recording.
    """
    path = Path(path)
    info = ScanInfo()
    states: list[State] = []
    commands: list[Command] = []
    syncs: list[tuple[float, Sync]] = []
    frame_locs: dict[str, tuple[list[float], list[tuple[int, int]]]] = {}
    frame_metas: dict[str, list[Any]] = {}  # format 2: image topic -> its FrameMeta records
    description: SceneDescription | None = None
    legacy_static: dict | None = None
    source: dict = {}
    meta: dict = {}
    gaussians = None
    invalid = 0
    for m in iter_messages(path, info=info):
        topic = m.topic
        try:
            if topic == TOPIC_STATE:
                s = State.decode(m.data)
                if states and s.bodies.names != states[0].bodies.names:
                    raise ProtocolError(f"state: bodies {s.bodies.names} differ from "
                                        f"{states[0].bodies.names}")
                states.append(s)
            elif topic == TOPIC_SYNC:
                syncs.append((m.t, Sync.decode(m.data)))
            elif topic == TOPIC_COMMAND:
                commands.append(Command(m.t, Trajectory.decode(m.data)))
            elif _is_frame_topic(topic):
                ts, locs = frame_locs.setdefault(topic, ([], []))
                if m.protobuf:
                    if m.companion is None or m.companion.schema != "realissim.FrameMeta":
                        raise ProtocolError("an image without its FrameMeta record")
                    frame_metas.setdefault(topic, []).append(m.companion._proto)
                ts.append(m.t)
                locs.append((m.chunk_offset, m.index))
            elif topic == TOPIC_SCENE:
                description = _scene(m, path)
            elif topic == LEGACY_TOPIC_SCENE_STATIC:
                legacy_static = _decode_map(m, path)
            elif topic == LEGACY_TOPIC_SCENE_SOURCE:
                source = _decode_map(m, path)
            elif topic == TOPIC_META_START:
                meta.update(_decode_map(m, path))
            elif topic == TOPIC_META_END:
                meta.update(_decode_map(m, path))
            elif topic == TOPIC_SCENE_GAUSSIANS:
                gaussians = _decode_map(m, path)
        except ProtocolError as e:
            invalid += 1
            if invalid <= 3:
                log.warning("%s: skipping a bad %s message: %s", path, topic, e)
    if description is None and legacy_static is not None:
        try:
            description = SceneDescription.from_legacy_static(
                legacy_static, str(source.get("yaml", "")))
        except ProtocolError as e:
            raise RecordingError(f"{path}: its '{LEGACY_TOPIC_SCENE_STATIC}' (a recording "
                                 f"from before '{TOPIC_SCENE}') is unreadable: {e}") from None
    if description is None:
        raise RecordingError(f"{path}: no '{TOPIC_SCENE}' message: not a realissim "
                             f"recording, or cut before its first chunk ({info.error or 'ok'})")
    if info.error:
        log.info("%s: truncated after %d of %d bytes (%s); read %d states", path,
                 info.valid_bytes, info.file_bytes, info.error, len(states))
    for k, v in info.metadata.get(METADATA_NAME, {}).items():
        meta.setdefault(k, v)  # the end record only fills gaps: messages keep their types
    meta.pop("v", None)
    b = len(states[0].bodies.names) if states else len(description.bodies)
    rate = description.rate
    t = _stack([s.sim_time for s in states], ())
    seq = _stack([s.seq for s in states], (), np.int64)
    frames, renders = {}, {}
    for topic, (ts, locs) in sorted(frame_locs.items()):
        fs = FrameSeq(path, topic, np.array(ts), locs, frame_metas.get(topic))
        parts = topic.split("/")
        (frames if parts[0] == "camera" else renders)[parts[1]] = fs
    return Recording(
        path=path, scene_yaml=description.scene_yaml, scene_hash=description.hash,
        scene=description,
        metadata=meta, complete=info.complete, error=info.error, t=t,
        wall_time=_stack([s.wall_time for s in states], ()), seq=seq,
        mode=np.array([s.mode for s in states], dtype=str),
        q=_stack([s.q for s in states], (DOF,)), qd=_stack([s.qd for s in states], (DOF,)),
        q_des=_stack([s.q_des for s in states], (DOF,)),
        body_names=list(states[0].bodies.names) if states else
        [bd.name for bd in description.bodies],
        body_pos=_stack([s.bodies.pos for s in states], (b, 3)),
        body_quat=_stack([s.bodies.quat for s in states], (b, 4)),
        body_linvel=_stack([s.bodies.linvel for s in states], (b, 3)),
        body_angvel=_stack([s.bodies.angvel for s in states], (b, 3)),
        ee_pos=_stack([s.ee_pos for s in states], (3,)),
        traj_id=np.array([s.traj_id for s in states], dtype=str),
        traj_index=_stack([s.traj_index for s in states], (), np.int64),
        traj_progress=_stack([s.traj_progress for s in states], ()),
        traj_done=_stack([s.traj_done for s in states], (), bool),
        commands=commands, sync=_sync_series(syncs), frames=frames, renders=renders,
        gaussians=gaussians, invalid=invalid, runs=find_runs(seq, t, rate, tol))


def load_folder(folder: str | Path, pattern: str = "*.mcap",
                skip_errors: bool = False) -> list[Recording]:
    """Every recording in ``folder`` (sorted by name); ``skip_errors`` logs and skips bad files."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError(f"{folder}: not a folder")
    out = []
    for p in sorted(folder.glob(pattern)):
        try:
            out.append(load_recording(p))
        except RecordingError as e:
            if not skip_errors:
                raise
            log.warning("skipping %s", e)
    return out
