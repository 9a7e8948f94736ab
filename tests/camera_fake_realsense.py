"""A stand-in for the ``pyrealsense2`` module with a simulated device bus, for the camera tests.

Only the calls the realsense backend makes exist. What a real camera enforces is
enforced here: only the colour modes the device offers resolve, a device streams to
one pipeline at a time, frames come at the mode's rate, an unplugged device times out
in ``wait_for_frames`` with librealsense's message, and a frame's buffer is recycled
by the next ``wait_for_frames`` (so a caller that does not copy sees its image change).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

stream = SimpleNamespace(color="color", depth="depth")
format = SimpleNamespace(rgb8="rgb8", bgr8="bgr8", z16="z16")  # noqa: A001 (pyrealsense2's name)
camera_info = SimpleNamespace(serial_number="serial_number", name="name")
timestamp_domain = SimpleNamespace(hardware_clock="hardware_clock", system_time="system_time",
                                   global_time="global_time")


@dataclass
class FakeDevice:
    """One simulated camera on the bus."""

    serial: str
    modes: set[tuple[int, int, int]] = field(default_factory=lambda: {(640, 480, 30),
                                                                       (320, 240, 60)})
    domain: str = "global_time"
    fx: float = 300.0
    streaming: bool = False
    frames: int = 0


_lock = threading.Lock()
_bus: dict[str, FakeDevice] = {}


def plug(dev: FakeDevice) -> FakeDevice:
    """Connect a device to the bus."""
    with _lock:
        _bus[dev.serial] = dev
    return dev


def unplug(serial: str) -> None:
    """Pull a device's cable: it leaves the bus and its stream stops."""
    with _lock:
        dev = _bus.pop(serial, None)
    if dev is not None:
        dev.streaming = False


def reset() -> None:
    """Empty the bus."""
    with _lock:
        _bus.clear()


def pattern(serial: str, k: int, w: int, h: int) -> np.ndarray:
    """The image frame ``k`` of a device shows: its index in every pixel's red channel."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = k % 256
    img[..., 1] = (k // 256) % 256
    img[..., 2] = sum(map(ord, serial)) % 256
    return img


class _Device:
    def __init__(self, dev: FakeDevice):
        self._dev = dev

    def get_info(self, what: str) -> str:
        if what == camera_info.serial_number:
            return self._dev.serial
        return "Intel RealSense D435 (fake)"


class context:  # noqa: N801 (pyrealsense2's name)
    def query_devices(self) -> list[_Device]:
        with _lock:
            return [_Device(d) for d in _bus.values()]


class config:  # noqa: N801
    def __init__(self) -> None:
        self.serial: str | None = None
        self.color: tuple[int, int, str, int] | None = None

    def enable_device(self, serial: str) -> None:
        self.serial = serial

    def enable_stream(self, s: str, w: int, h: int, fmt: str, fps: int) -> None:
        if s == stream.color:
            self.color = (w, h, fmt, fps)

    def _resolve(self) -> tuple[FakeDevice, tuple[int, int, int]]:
        with _lock:
            dev = _bus.get(self.serial) if self.serial else next(iter(_bus.values()), None)
        if dev is None or self.color is None:
            raise RuntimeError("Couldn't resolve requests")
        w, h, fmt, fps = self.color
        if fmt != format.rgb8 or (w, h, fps) not in dev.modes:
            raise RuntimeError("Couldn't resolve requests")
        return dev, (w, h, fps)

    def can_resolve(self, _wrapper: object) -> bool:
        try:
            self._resolve()
        except RuntimeError:
            return False
        return True


class pipeline_wrapper:  # noqa: N801
    def __init__(self, pipe: pipeline):
        self.pipe = pipe


@dataclass
class _Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float


class _Profile:
    def __init__(self, intr: _Intrinsics):
        self._intr = intr

    def get_stream(self, _s: str) -> _Profile:
        return self

    def as_video_stream_profile(self) -> _Profile:
        return self

    def get_intrinsics(self) -> _Intrinsics:
        return self._intr


class _Frame:
    def __init__(self, buf: np.ndarray, stamp_ms: float, domain: str):
        self._buf, self._stamp, self._domain = buf, stamp_ms, domain

    def __bool__(self) -> bool:
        return True

    def get_data(self) -> memoryview:
        return memoryview(self._buf)

    def get_timestamp(self) -> float:
        return self._stamp

    def get_frame_timestamp_domain(self) -> str:
        return self._domain


class _Frameset:
    def __init__(self, color: _Frame):
        self._color = color

    def get_color_frame(self) -> _Frame:
        return self._color


class pipeline:  # noqa: N801
    def __init__(self, _ctx: context | None = None):
        self._dev: FakeDevice | None = None
        self._mode: tuple[int, int, int] | None = None
        self._buf: np.ndarray | None = None
        self._next = 0.0

    def start(self, cfg: config) -> _Profile:
        if self._dev is not None:
            raise RuntimeError("start() cannot be called before stop()")
        dev, (w, h, fps) = cfg._resolve()
        if dev.streaming:
            raise RuntimeError("xioctl(VIDIOC_S_FMT) failed, errno=16 Last Error: Device or "
                               "resource busy")
        dev.streaming = True
        self._dev, self._mode = dev, (w, h, fps)
        self._buf = np.zeros((h, w, 3), np.uint8)  # one recycled buffer, like a frame pool
        self._next = time.monotonic()
        return _Profile(_Intrinsics(w, h, dev.fx, dev.fx, (w - 1) / 2, (h - 1) / 2))

    def wait_for_frames(self, timeout_ms: int = 5000) -> _Frameset:
        dev = self._dev
        if dev is None:
            raise RuntimeError("wait_for_frames cannot be called before start()")
        if not dev.streaming:  # unplugged: nothing arrives
            time.sleep(timeout_ms / 1000)
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        w, h, fps = self._mode
        now = time.monotonic()
        if self._next > now:
            time.sleep(self._next - now)
        self._next = max(self._next, now) + 1.0 / fps
        self._buf[...] = pattern(dev.serial, dev.frames, w, h)  # overwrites the last frame
        dev.frames += 1
        stamp = time.time() * 1e3 if dev.domain != "hardware_clock" else 1234.5 * dev.frames
        return _Frameset(_Frame(self._buf, stamp, dev.domain))

    def stop(self) -> None:
        if self._dev is None:
            raise RuntimeError("stop() cannot be called before start()")
        self._dev.streaming = False
        self._dev = None
