"""MCAP recording of the twin: one file per demonstration, written off the tick thread.

The file layout, topic names, schemas and the reader are the protocol's
(:mod:`realissim.protocol.recording`, :mod:`realissim.protocol.mcap_proto`); this is
the writer. The scene is stored as its ``SceneDescription`` (``scene/description``),
flushed at once.

Channels are protobuf with their schemas in the file (``foxglove.*`` for images,
calibrations and transforms), so Foxglove and Rerun open a recording as it is. The
tick thread only queues the msgpack payload it already has; the writer thread turns
it into protobuf records.

Times: ``log_time`` and ``publish_time`` are the wall clock (``time.time_ns()``) when
the message was handed to the recorder; the twin's **sim time** is a field of every
record (``sim_time``; for images in their ``<topic>/meta`` record).

Crash safety: mcap's chunked ``Writer`` keeps the open chunk in memory and writes it
only when it outgrows ``chunk_size``, and the file object buffers on top of that. The
writer thread therefore calls ``Writer.flush()`` (finishes the chunk and flushes the
file) every ``flush_s`` seconds, so a killed process loses at most the last
``flush_s`` of data plus what was still queued. ``fsync`` (optional) protects
against power loss as well; a process kill alone does not need it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import threading
import time
from collections import deque
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from realissim.protocol import mcap_proto
from realissim.protocol.codec import DecodeError, decode, encode
from realissim.protocol.keys import SCHEMA_VERSION, check_name
from realissim.protocol.messages import (
    CameraFrame,
    CameraInfo,
    Message,
    State,
    Sync,
    Trajectory,
)
from realissim.protocol.recording import (
    METADATA_NAME,
    PROFILE,
    TOPIC_COMMAND,
    TOPIC_META_END,
    TOPIC_META_START,
    TOPIC_SCENE,
    TOPIC_SCENE_GAUSSIANS,
    TOPIC_STATE,
    TOPIC_SYNC,
    RecordingError,
    camera_info_topic,
    camera_topic,
    render_topic,
)

from .describe import describe_scene
from .scene import Scene

log = logging.getLogger("realissim.recording")

_POLL_S = 0.05  # writer thread wake-up period
_WAKE_ITEMS = 256
_WAKE_BYTES = 8 << 20
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


def twind_version() -> str:
    """Installed version of the realissim distribution."""
    try:
        return importlib_metadata.version("realissim")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def new_recording_path(folder: str | Path, prefix: str = "demo") -> Path:
    """A fresh ``<folder>/<prefix>-YYYYmmdd-HHMMSS.mcap`` path (``-NNN`` added if taken).

    ``prefix`` is usually the scene name; characters a file name should not hold become ``_``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    prefix = re.sub(r"[^A-Za-z0-9_.-]", "_", str(prefix)).lstrip(".") or "demo"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    p = folder / f"{prefix}-{stamp}.mcap"
    if not p.exists():
        return p
    for n in range(1, 1000):
        p = folder / f"{prefix}-{stamp}-{n:03d}.mcap"
        if not p.exists():
            return p
    raise RecordingError(f"{folder}: no free recording name for {prefix}-{stamp}")


def _sim_time(t: float) -> float:
    """A log time as the recorder stores it: finite (else RecordingError), never negative."""
    if not math.isfinite(t):
        raise RecordingError(f"log time {t!r} is not finite")
    return max(0.0, float(t))


def _payload(msg: Message | Mapping | bytes | bytearray | memoryview, what: str) -> bytes:
    """msgpack bytes of a message, a wire dict (``v`` added if missing) or a ready payload."""
    if isinstance(msg, bytes | bytearray | memoryview):
        return bytes(msg)
    if isinstance(msg, Message):
        return msg.encode()
    if isinstance(msg, Mapping):
        d = dict(msg)
        d.setdefault("v", SCHEMA_VERSION)
        try:
            return encode(d)
        except TypeError as e:
            raise RecordingError(f"{what}: cannot encode the wire dict ({e})") from None
    raise RecordingError(f"{what}: expected a message, a wire dict or bytes, "
                         f"got {type(msg).__name__}")


def _check_topic(topic: str) -> str:
    if not isinstance(topic, str) or not topic or topic.startswith("/") or topic.endswith("/"):
        raise RecordingError(f"topic {topic!r} must be a non-empty relative key like 'events'")
    for part in topic.split("/"):
        try:
            check_name(part, "topic chunk")
        except ValueError as e:
            raise RecordingError(f"topic {topic!r}: {e}") from None
    return topic


def _metadata_strings(d: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata records hold str -> str: JSON for anything that is not a string."""
    def conv(v: Any) -> Any:
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, np.generic):
            return v.item()
        if isinstance(v, dict):
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        if isinstance(v, bytes):
            return f"<{len(v)} bytes>"
        return v

    return {str(k): v if isinstance(v, str) else json.dumps(conv(v)) for k, v in d.items()}


class Recorder:
    """Writes one MCAP recording; ``write_*`` only enqueue, a thread does the I/O.

    Every ``write_*`` returns True if the message was queued and False if it was
    dropped (queue full, recorder closed or failed); it never blocks and never
    raises on I/O trouble, so the daemon's tick is safe to call it. ``log_time``
    arguments are **sim time in seconds**; by default a state's own ``sim_time``,
    and for everything else the sim time of the last state written.
    """

    def __init__(self, path: str | Path, scene: Scene, metadata: Mapping[str, Any] | None = None,
                 *, gaussians: Mapping[str, np.ndarray] | None = None, start_time: float = 0.0,
                 chunk_size: int = 256 * 1024, flush_s: float = 0.5, compression: str = "zstd",
                 max_queue: int = 4096, max_queue_bytes: int = 256 << 20, fsync: bool = False,
                 overwrite: bool = False):
        if not isinstance(scene, Scene):
            raise RecordingError(f"scene must be a realissim Scene, got {type(scene).__name__}")
        if compression not in _COMPRESSION:
            raise RecordingError(f"compression {compression!r} is not one of {list(_COMPRESSION)}")
        if flush_s <= 0 or chunk_size <= 0 or max_queue <= 0 or max_queue_bytes <= 0:
            raise RecordingError("flush_s, chunk_size, max_queue and max_queue_bytes must be > 0")
        meta = dict(metadata or {})
        if not all(isinstance(k, str) for k in meta):
            raise RecordingError("metadata keys must be strings")
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise RecordingError(f"{self.path}: file exists (pass overwrite=True to replace it)")
        self.scene_hash = scene.hash
        self._flush_s, self._fsync = float(flush_s), bool(fsync)
        self._max_items, self._max_bytes = int(max_queue), int(max_queue_bytes)
        self._start_wall = time.time()
        self._start_time = float(start_time)
        self._start: dict[str, Any] = {
            "scene_name": scene.name, "scene_hash": scene.hash, "scene_path": scene.path,
            "twind_version": twind_version(),
            "schema_version": SCHEMA_VERSION, "started_wall": self._start_wall,
            "start_time": self._start_time, "rate": float(scene.physics.rate), **meta,
        }
        start_payload = _payload(self._start, TOPIC_META_START)  # fails early on bad metadata
        static = [
            (TOPIC_META_START, start_payload),
            (TOPIC_SCENE, describe_scene(scene).encode()),
        ]
        if gaussians is not None:
            if not isinstance(gaussians, Mapping):
                raise RecordingError("gaussians must be a map of name -> array")
            static.append((TOPIC_SCENE_GAUSSIANS, _payload(
                {str(k): np.asarray(v) for k, v in gaussians.items()}, TOPIC_SCENE_GAUSSIANS)))

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # closed in close()
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot create the recording ({e})") from None
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=_COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library=f"realissim/{twind_version()}")
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._chan_seq: dict[int, int] = {}
        for topic, payload in static:
            self._add(topic, payload, _sim_time(self._start_time), time.time_ns())
        self._writer.flush()  # the scene must survive even a crash in the first tick

        self._cond = threading.Condition()
        self._queue: deque[tuple[str, bytes, float, int]] = deque()
        self._queued_bytes = 0
        self._closing = False
        self._closed = False
        self._error: str | None = None
        self._last_time = self._start_time
        self._counts: dict[str, int] = {}
        self._dropped = 0
        self._states = 0
        self._first_state: bytes | None = None
        self._first_time: float | None = None
        self._bytes_written = 0
        self._summary: dict[str, Any] | None = None
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        log.info("recording to %s", self.path)

    # ------------------------------------------------------------ producer side
    def _enqueue(self, topic: str, payload: bytes, log_time: float) -> bool:
        sim_t = _sim_time(log_time)  # a bad time fails here, not in the writer thread
        with self._cond:
            if self._closing or self._error is not None:
                self._dropped += 1
                return False
            if (len(self._queue) >= self._max_items
                    or self._queued_bytes + len(payload) > self._max_bytes):
                self._dropped += 1
                return False
            self._queue.append((topic, payload, sim_t, time.time_ns()))
            self._queued_bytes += len(payload)
            self._counts[topic] = self._counts.get(topic, 0) + 1
            # The writer polls every _POLL_S; waking it per message would cost the tick a
            # thread switch (and the GIL) each time. Wake it early only for a large backlog.
            if len(self._queue) >= _WAKE_ITEMS or self._queued_bytes >= _WAKE_BYTES:
                self._cond.notify()
        return True

    def write_state(self, state: State | Mapping | bytes, log_time: float | None = None) -> bool:
        """Queue one tick's state (``State``, its wire dict, or its encoded payload).

        Passing the payload already published on Zenoh avoids a second encode; then
        give ``log_time`` (the state's sim time), else the payload is decoded for it.
        """
        payload = _payload(state, TOPIC_STATE)
        if log_time is None:
            if isinstance(state, State):
                log_time = state.sim_time
            elif isinstance(state, Mapping) and "sim_time" in state:
                log_time = float(state["sim_time"])
            else:
                try:
                    log_time = float(decode(payload)["sim_time"])
                except (DecodeError, KeyError, TypeError, ValueError) as e:
                    raise RecordingError(f"state: no sim_time to log it at ({e})") from None
        ok = self._enqueue(TOPIC_STATE, payload, log_time)
        if ok:
            self._last_time = float(log_time)
            if self._first_state is None:
                self._first_state, self._first_time = payload, float(log_time)
            self._states += 1
        return ok

    def write_command(self, traj: Trajectory | Mapping | bytes,
                      log_time: float | None = None) -> bool:
        """Queue a ``cmd/trajectory`` the twin accepted."""
        return self._enqueue(TOPIC_COMMAND, _payload(traj, TOPIC_COMMAND),
                             self._last_time if log_time is None else log_time)

    def write_sync(self, sync: Sync | Mapping | bytes, log_time: float | None = None) -> bool:
        """Queue a ``sync`` message (timing, photometric errors, wrenches)."""
        return self._enqueue(TOPIC_SYNC, _payload(sync, TOPIC_SYNC),
                             self._last_time if log_time is None else log_time)

    def write_frame(self, cam: str, frame: CameraFrame | Mapping | bytes,
                    log_time: float | None = None, render: bool = False) -> bool:
        """Queue a camera frame (``camera/<cam>/rgb``) or a twin render (``render=True``)."""
        topic = render_topic(cam) if render else camera_topic(cam)
        if log_time is None:
            st = frame.sim_time if isinstance(frame, CameraFrame) else -1.0
            log_time = st if st >= 0 else self._last_time
        return self._enqueue(topic, _payload(frame, topic), log_time)

    def write_camera_info(self, cam: str, info: CameraInfo | Mapping | bytes,
                          log_time: float | None = None) -> bool:
        """Queue a camera's ``camera/<cam>/info`` (a foxglove CameraCalibration in the file)."""
        topic = camera_info_topic(cam)
        return self._enqueue(topic, _payload(info, topic),
                             self._last_time if log_time is None else log_time)

    def write(self, topic: str, msg: Message | Mapping | bytes,
              log_time: float | None = None) -> bool:
        """Queue a message on any other topic (``robot/measured``, ``events``, ``lab/truth``)."""
        topic = _check_topic(topic)
        return self._enqueue(topic, _payload(msg, topic),
                             self._last_time if log_time is None else log_time)

    def status(self) -> dict[str, Any]:
        """Counts so far: path, states, messages per topic, dropped, queued, error."""
        with self._cond:
            return {"path": str(self.path), "recording": not self._closing,
                    "states": self._states, "messages": dict(self._counts),
                    "dropped": self._dropped, "queued": len(self._queue),
                    "bytes": self._bytes_written, "error": self._error,
                    "duration": (self._last_time - self._first_time
                                 if self._first_time is not None else 0.0)}

    def close(self, success: bool | None = None, note: str = "") -> dict[str, Any]:
        """Write the end message and metadata, finish the file; returns :meth:`status`.

        Idempotent: later calls return the first call's summary.
        """
        if self._summary is not None:
            return self._summary
        if success is not None and not isinstance(success, bool):
            raise RecordingError("success must be True, False or None")
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join()
        st = self.status()
        end = {"success": success, "note": str(note), "states": st["states"],
               "dropped": st["dropped"], "ended_wall": time.time(), "end_time": self._last_time,
               "duration": st["duration"], "start_pose": self._start_pose()}
        if self._error is None:
            try:
                self._add(TOPIC_META_END, _payload(end, TOPIC_META_END), self._last_time,
                          time.time_ns())
                self._writer.add_metadata(METADATA_NAME, _metadata_strings({**self._start, **end}))
                self._writer.finish()
            except Exception as e:  # disk full, closed fd: report it, don't crash the caller
                self._error = f"{type(e).__name__}: {e}"
                log.error("recording %s: finishing failed: %s", self.path, self._error)
        try:
            self._file.close()
        except OSError as e:
            self._error = self._error or f"close: {e}"
        if self.path.exists():
            self._bytes_written = self.path.stat().st_size
        self._summary = {**self.status(), "recording": False, "success": success, "note": note}
        log.info("recording %s closed: %d states, %d dropped", self.path, st["states"],
                 st["dropped"])
        return self._summary

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ writer thread
    def _start_pose(self) -> dict | None:
        if self._first_state is None:
            return None
        try:
            d = decode(self._first_state)
            b = d["bodies"]
            return {"q": np.asarray(d["q"]).tolist(), "bodies": {
                n: {"pos": np.asarray(b["pos"][i]).tolist(),
                    "quat": np.asarray(b["quat"][i]).tolist()}
                for i, n in enumerate(b["names"])}}
        except (DecodeError, KeyError, TypeError, IndexError):
            return None  # a raw payload we were handed is not a State: no start pose

    def _add(self, topic: str, payload: bytes, sim_t: float, wall_ns: int) -> None:
        for rtopic, schema, data in mcap_proto.to_records(topic, payload, sim_t, wall_ns):
            # a topic may change schema (a camera switching rgb8 -> jpeg): one channel each
            ch = self._channels.get((rtopic, schema))
            if ch is None:
                sid = self._schemas.get(schema)
                if sid is None:
                    sid = self._schemas[schema] = self._writer.register_schema(
                        schema, mcap_proto.ENCODING, mcap_proto.schema_data(schema))
                ch = self._channels[(rtopic, schema)] = self._writer.register_channel(
                    topic=rtopic, message_encoding=mcap_proto.ENCODING, schema_id=sid,
                    metadata={"schema_version": str(SCHEMA_VERSION),
                              "format_version": str(mcap_proto.FORMAT_VERSION)})
                self._chan_seq[ch] = 0
            seq = self._chan_seq[ch]
            self._chan_seq[ch] = seq + 1
            self._writer.add_message(channel_id=ch, log_time=wall_ns, data=data,
                                     publish_time=wall_ns, sequence=seq)

    def _flush(self) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._bytes_written = self._file.tell()

    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_s
        while True:
            with self._cond:
                if not self._closing:
                    self._cond.wait(max(0.0, min(_POLL_S, next_flush - time.monotonic())))
                batch, self._queue = self._queue, deque()
                self._queued_bytes = 0
                closing = self._closing
            try:
                for item in batch:
                    self._add(*item)
                if closing or time.monotonic() >= next_flush:
                    self._flush()
                    next_flush = time.monotonic() + self._flush_s
            except Exception as e:  # I/O failure: stop recording, keep the daemon alive
                with self._cond:
                    self._error = f"{type(e).__name__}: {e}"
                    self._closing = True
                log.error("recording %s failed: %s", self.path, self._error)
                return
            if closing:
                with self._cond:
                    if not self._queue:
                        return
