"""Frame ingest and freshness: decode and validate off the tick, keep the newest per camera.

The Zenoh callback thread calls :meth:`FrameStore.accept`; the tick reads
:meth:`FrameStore.latest`. A frame that reaches the tick is decoded rgb8 of its
camera's size, so nothing in a frame's content can fail a tick. Stamps are bounded
against the receive time, so a frame stamped in the future cannot lock a camera out.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Iterable, Mapping
from typing import Protocol

import numpy as np

from realissim.protocol.messages import CameraFrame, ProtocolError

MAX_FUTURE_S = 0.5  # a frame stamped further ahead of its arrival is refused


class FrameClock(Protocol):
    """How old a frame is: the one freshness policy of the correction."""

    def age(self, frame: CameraFrame, wall_now: float, sim_now: float) -> float:
        """Age of ``frame`` in seconds (may be slightly negative within the future bound)."""
        ...


class WallClock:
    """Real time: a frame's age is wall time since its capture stamp."""

    def age(self, frame: CameraFrame, wall_now: float, sim_now: float) -> float:
        """``wall_now - frame.stamp``."""
        return wall_now - frame.stamp

    def __repr__(self) -> str:
        return "WallClock()"


class SimClock:
    """Lockstep: the world runs on sim time, so a frame is as old as the sim time behind it."""

    def age(self, frame: CameraFrame, wall_now: float, sim_now: float) -> float:
        """``sim_now - frame.sim_time`` (frames without a sim time are infinitely old)."""
        if frame.sim_time < 0:
            return math.inf
        return sim_now - frame.sim_time

    def __repr__(self) -> str:
        return "SimClock()"


def decode_rgb8(frame: CameraFrame) -> CameraFrame:
    """``frame`` as rgb8 (JPEG decoded with OpenCV), or ProtocolError saying why not."""
    if frame.encoding == "rgb8":
        if len(frame.data) != frame.width * frame.height * 3:
            raise ProtocolError(f"camera/rgb: rgb8 data has {len(frame.data)} bytes, "
                                f"{frame.width}x{frame.height} needs "
                                f"{frame.width * frame.height * 3}")
        return frame
    if frame.encoding != "jpeg":
        raise ProtocolError(f"camera/rgb: unknown encoding {frame.encoding!r}")
    import cv2

    try:
        bgr = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:  # OpenCV raises on some truncated streams instead of returning None
        raise ProtocolError(f"camera/rgb: data is not a decodable JPEG ({e})") from None
    if bgr is None:
        raise ProtocolError("camera/rgb: data is not a decodable JPEG")
    if bgr.shape[:2] != (frame.height, frame.width):
        raise ProtocolError(f"camera/rgb: JPEG is {bgr.shape[1]}x{bgr.shape[0]}, the frame says "
                            f"{frame.width}x{frame.height}")
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    return dataclasses.replace(frame, data=rgb.tobytes(), encoding="rgb8")


class FrameStore:
    """The newest valid, decoded frame of every real camera; thread-safe."""

    def __init__(self, cameras: Mapping[str, tuple[int, int]], virtual: Iterable[str] = (),
                 max_future_s: float = MAX_FUTURE_S):
        self.sizes = dict(cameras)  # real camera name -> (width, height)
        self.virtual = frozenset(virtual)
        self.max_future_s = float(max_future_s)
        self._lock = threading.Lock()
        self._frames: dict[str, CameraFrame] = {}
        self._recv: dict[str, float] = {}

    @classmethod
    def from_scene(cls, scene, max_future_s: float = MAX_FUTURE_S) -> FrameStore:
        """A store for the real cameras of ``scene``."""
        return cls({c.name: (c.width, c.height) for c in scene.cameras if c.real},
                   [c.name for c in scene.cameras if not c.real], max_future_s)

    def validate(self, cam: str, frame: CameraFrame, recv_wall: float) -> CameraFrame:
        """The decoded frame, or ProtocolError with the reason it cannot be used."""
        size = self.sizes.get(cam)
        if size is None:
            if cam in self.virtual:
                raise ProtocolError(f"camera/rgb: camera {cam!r} is virtual in this scene")
            raise ProtocolError(f"camera/rgb: unknown camera {cam!r} (scene cameras: "
                                f"{sorted(self.sizes)})")
        if (frame.width, frame.height) != size:
            raise ProtocolError(f"camera/rgb: frame is {frame.width}x{frame.height}, camera "
                                f"{cam!r} is {size[0]}x{size[1]}")
        ahead = frame.stamp - recv_wall
        if not math.isfinite(frame.stamp) or ahead > self.max_future_s:
            raise ProtocolError(f"camera/rgb: stamp {frame.stamp!r} is {ahead:.3g} s ahead of "
                                f"its arrival (at most {self.max_future_s:g} s)")
        if not math.isfinite(frame.sim_time):
            raise ProtocolError(f"camera/rgb: sim_time {frame.sim_time!r} is not finite")
        return decode_rgb8(frame)

    def accept(self, cam: str, frame: CameraFrame, recv_wall: float) -> CameraFrame:
        """Validate and decode ``frame`` (ProtocolError if unusable) and keep it if newest."""
        frame = self.validate(cam, frame, recv_wall)
        with self._lock:
            old = self._frames.get(cam)
            # the newest stamp wins; an older one is taken only once the kept frame has sat
            # longer than the future bound (the source's clock went back, e.g. a restart)
            if (old is None or frame.stamp >= old.stamp
                    or recv_wall - self._recv[cam] > self.max_future_s):
                self._frames[cam] = frame
                self._recv[cam] = recv_wall
        return frame

    def latest(self) -> dict[str, CameraFrame]:
        """A snapshot of the newest frame of every camera that has one."""
        with self._lock:
            return dict(self._frames)

    def clear(self) -> None:
        """Forget every frame (e.g. when the twin goes offline)."""
        with self._lock:
            self._frames.clear()
            self._recv.clear()
