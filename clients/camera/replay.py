"""Replay of the camera frames in an MCAP recording, frame for frame with their stamps.

Every frame of the chosen cameras is republished in file order with its recorded
payload byte for byte (``seq``, ``stamp``, ``sim_time`` untouched), paced by the
original capture stamps scaled by ``speed`` (0: as fast as possible). A replay is a
reproducible input, so unlike a live camera it never drops: its frame publishers
use ``CongestionControl.BLOCK``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from realissim.protocol.messages import CameraFrame, CameraInfo, ProtocolError
from realissim.protocol.recording import (
    RecordingError,
    camera_topic,
    iter_messages,
    load_recording,
)

from .base import CameraConfigError
from .publisher import CameraWire

log = logging.getLogger("realissim.camera.replay")
DEFAULT_MAX_GAP_S = 2.0  # a longer pause in the recording (operator break) is cut to this


@dataclass(frozen=True)
class ReplayFrame:
    """One recorded frame: its camera, the payload as recorded, and the decoded frame."""

    cam: str
    payload: bytes
    frame: CameraFrame


class ReplaySource:
    """The camera frames of one recording (``Recorder.write_frame`` topics)."""

    def __init__(self, path: str | Path, cameras: list[str] | None = None):
        self.path = Path(path)
        try:
            rec = load_recording(self.path)
        except RecordingError as e:
            raise CameraConfigError(f"replay: {e}") from None
        available = sorted(rec.frames)
        if not available:
            raise CameraConfigError(f"replay: {self.path} holds no camera frames (record with "
                                    "frames to replay them)")
        chosen = list(dict.fromkeys(cameras)) if cameras else available
        missing = [c for c in chosen if c not in rec.frames]
        if missing:
            raise CameraConfigError(f"replay: {self.path} has no frames of camera(s) {missing} "
                                    f"(it has {available})")
        self.cameras = chosen
        self.counts = {c: len(rec.frames[c]) for c in chosen}
        self.complete = rec.complete
        self._scene_cams = {c.name: c for c in rec.scene.cameras}
        self.invalid = 0  # recorded frames that failed validation and were skipped

    def __len__(self) -> int:
        return sum(self.counts.values())

    def __iter__(self) -> Iterator[ReplayFrame]:
        """Frames of the chosen cameras in file order (the order they were recorded)."""
        topics = {camera_topic(c): c for c in self.cameras}
        for m in iter_messages(self.path, topics=list(topics)):
            try:
                frame = CameraFrame.decode(m.data)
            except ProtocolError as e:
                self.invalid += 1
                log.warning("%s: skipping a bad %s frame: %s", self.path, m.topic, e)
                continue
            yield ReplayFrame(topics[m.topic], bytes(m.data), frame)

    def info(self, cam: str) -> CameraInfo | None:
        """The recorded scene's calibration of ``cam`` (None if unknown or robot-mounted)."""
        c = self._scene_cams.get(cam)
        if c is None or c.attach:
            return None
        try:
            info = CameraInfo(c.width, c.height, np.asarray(c.K, np.float64),
                              np.asarray(c.T, np.float64))
            return CameraInfo.decode(info.encode())
        except ProtocolError as e:
            log.warning("%s: no usable calibration of %s in the scene (%s)", self.path, cam, e)
            return None


class Pacer:
    """Waits until each stamp's due time: gaps between stamps divided by ``speed``.

    Frames come in file order; a stamp earlier than one already seen (two cameras
    interleaved, a clock step) is due at once, and a gap longer than ``max_gap_s``
    (a pause in the recording) is cut to it. ``speed`` 0 never waits.
    """

    def __init__(self, speed: float = 1.0, max_gap_s: float = DEFAULT_MAX_GAP_S):
        if not (math.isfinite(speed) and speed >= 0):
            raise ValueError(f"speed must be >= 0, got {speed}")
        if not max_gap_s > 0:
            raise ValueError(f"max gap must be > 0, got {max_gap_s}")
        self.speed, self.max_gap_s = float(speed), float(max_gap_s)
        self._t0: float | None = None  # monotonic time of the first frame
        self._clock = 0.0  # recorded seconds elapsed since the first frame (gaps cut)
        self._last: float | None = None  # newest stamp seen
        self.cut = 0  # gaps that were shortened

    def due(self, stamp: float) -> float:
        """Monotonic time at which the frame stamped ``stamp`` is due."""
        if self._t0 is None:
            self._t0, self._last = time.monotonic(), stamp
            return self._t0
        gap = stamp - self._last
        if gap > self.max_gap_s:
            self.cut += 1
            gap = self.max_gap_s
        if gap > 0:
            self._clock += gap
            self._last = stamp
        return self._t0 + (self._clock / self.speed if self.speed > 0 else 0.0)


@dataclass
class ReplayStats:
    """What a replay did."""

    published: int = 0
    late_s_max: float = 0.0  # furthest a frame went out after its due time
    wall_s: float = 0.0
    stopped: bool = False  # stopped before the last frame


def run_replay(source: ReplaySource, wire: CameraWire, stop: threading.Event,
               speed: float = 1.0, max_gap_s: float = DEFAULT_MAX_GAP_S,
               info_period_s: float = 1.0,
               on_frame: Callable[[ReplayFrame], None] | None = None) -> ReplayStats:
    """Publish every frame of ``source`` on ``wire`` at its pace until done or ``stop``."""
    pacer = Pacer(speed, max_gap_s)
    infos = {c: source.info(c) for c in source.cameras}
    for c, info in infos.items():
        if info is None:
            wire.event("camera", f"replay {c}: the recording has no fixed calibration of it; "
                       "publishing no camera info", "warning", camera=c)
    infos = {c: i for c, i in infos.items() if i is not None}
    st = ReplayStats()
    t_start = next_info = time.monotonic()

    def publish_infos(now: float) -> float:
        for c, info in infos.items():
            wire.info(c, info)
        return now + info_period_s

    next_info = publish_infos(t_start)
    for item in source:
        due = pacer.due(item.frame.stamp)
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_info:
                next_info = publish_infos(now)
            if now >= due:
                break
            stop.wait(min(due - now, next_info - now, 0.1))
        if stop.is_set():
            st.stopped = True
            break
        st.late_s_max = max(st.late_s_max, time.monotonic() - due)
        wire.frame(item.cam, item.payload)
        st.published += 1
        if on_frame is not None:
            on_frame(item)
    st.wall_s = time.monotonic() - t_start
    cut = f", {pacer.cut} long gaps cut to {max_gap_s} s" if pacer.cut else ""
    skipped = f", {source.invalid} invalid frames skipped" if source.invalid else ""
    wire.event("camera", f"replay of {source.path.name} {'stopped' if st.stopped else 'done'}: "
               f"{st.published} of {len(source)} frames in {st.wall_s:.2f} s{cut}{skipped}",
               "info", published=st.published, total=len(source), stopped=st.stopped,
               late_ms_max=round(1e3 * st.late_s_max, 3))
    return st
