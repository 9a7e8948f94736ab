"""Intel RealSense colour stream through pyrealsense2 (imported only when used).

pyrealsense2 is not a dependency of realissim: ``pip install pyrealsense2``; its
wheel loads the system library ``libusb-1.0-0`` (``apt-get install libusb-1.0-0``).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from .base import CameraConfigError, CameraError, Capture, check_image

log = logging.getLogger("realissim.camera.realsense")
INSTALL_HINT = ("pip install pyrealsense2; it needs the system library libusb-1.0-0 "
                "(apt-get install libusb-1.0-0)")
MAX_CLOCK_SKEW_S = 1.0  # a device stamp further than this from the host clock is not trusted


def import_pyrealsense2() -> Any:
    """The pyrealsense2 module, or CameraConfigError saying what to install."""
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        text = str(e)
        if "libusb" in text:
            raise CameraConfigError(
                f"realsense: pyrealsense2 is installed but cannot load libusb-1.0 ({text}); "
                "install the system library: apt-get install libusb-1.0-0") from None
        raise CameraConfigError(f"realsense: the pyrealsense2 package is missing ({text}); "
                                f"{INSTALL_HINT}") from None
    except OSError as e:  # a broken shared library below the Python module
        raise CameraConfigError(f"realsense: pyrealsense2 failed to load ({e}); "
                                f"{INSTALL_HINT}") from None
    if not hasattr(rs, "pipeline"):  # the PyPI wheel nests the extension one level down
        rs = getattr(rs, "pyrealsense2", rs)
    return rs


class RealSenseSource:
    """The rgb8 colour stream of one RealSense (by serial number, or the only one connected).

    Stamps: the frame's own timestamp when librealsense maps it to the host clock
    (``global_time`` or ``system_time`` domains, ms since the epoch), else the host
    time at arrival. Intrinsics come from the stream profile.
    """

    def __init__(self, serial: str | None = None, width: int = 640, height: int = 480,
                 fps: int = 30, timeout_ms: int = 1000):
        if serial is not None and (not isinstance(serial, str) or not serial.strip()):
            raise CameraConfigError(f"realsense serial must be a non-empty string, got {serial!r}")
        for what, v in (("width", width), ("height", height), ("fps", fps),
                        ("timeout_ms", timeout_ms)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise CameraConfigError(f"realsense {what} must be a positive integer, got {v!r}")
        self.serial, self.width, self.height, self.fps = serial, width, height, fps
        self.timeout_ms = timeout_ms
        self.name = f"realsense:{serial or 'any'}"
        self._rs: Any = None
        self._pipe: Any = None
        self._K: np.ndarray | None = None
        self._warned_clock = False

    def open(self) -> None:
        """Start streaming; CameraError if the device is not connected (yet)."""
        if self._pipe is not None:
            return
        rs = self._rs = self._rs or import_pyrealsense2()
        ctx = rs.context()
        try:
            serials = [d.get_info(rs.camera_info.serial_number) for d in ctx.query_devices()]
        except RuntimeError as e:
            raise CameraError(f"{self.name}: cannot list devices ({e})") from None
        if not serials:
            raise CameraError(f"{self.name}: no RealSense device connected")
        if self.serial is None and len(serials) > 1:
            raise CameraConfigError(f"realsense: {len(serials)} devices connected "
                                    f"({', '.join(serials)}): choose one with --serial")
        if self.serial is not None and self.serial not in serials:
            raise CameraError(f"{self.name}: not connected (connected: {', '.join(serials)})")
        serial = self.serial or serials[0]
        cfg = rs.config()
        cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipe = rs.pipeline(ctx)
        if not cfg.can_resolve(rs.pipeline_wrapper(pipe)):
            raise CameraConfigError(
                f"realsense {serial}: no colour mode {self.width}x{self.height} rgb8 at "
                f"{self.fps} fps (list the modes with rs-enumerate-devices)")
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:  # busy, or unplugged between listing and starting
            raise CameraError(f"realsense {serial}: cannot start streaming ({e})") from None
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy],
                            [0.0, 0.0, 1.0]])
        self._pipe = pipe
        log.info("realsense %s streaming %dx%d rgb8 at %d fps", serial, self.width, self.height,
                 self.fps)

    def read(self) -> Capture | None:
        """The next colour frame (copied out of librealsense's buffer) and its stamp."""
        if self._pipe is None:
            raise CameraError(f"{self.name}: not open")
        try:
            frames = self._pipe.wait_for_frames(self.timeout_ms)
        except RuntimeError as e:  # "Frame didn't arrive within ...": gone or stalled
            raise CameraError(f"{self.name}: no frame within {self.timeout_ms} ms ({e})") from None
        arrived = time.time()
        color = frames.get_color_frame()
        if not color:
            return None
        # librealsense recycles the buffer once the frame is released: copy it now
        img = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        img = check_image(img, self.name)
        if img.shape[:2] != (self.height, self.width):
            raise CameraError(f"{self.name}: frame is {img.shape[1]}x{img.shape[0]}, "
                              f"expected {self.width}x{self.height}")
        return img, self._stamp(color, arrived)

    def intrinsics(self) -> np.ndarray | None:
        """K of the colour stream (known once open)."""
        return None if self._K is None else self._K.copy()

    def close(self) -> None:
        """Stop streaming."""
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError as e:  # stopping an unplugged device may fail
                log.debug("%s: stop failed: %s", self.name, e)

    def _stamp(self, frame: Any, arrived: float) -> float:
        rs = self._rs
        domain = frame.get_frame_timestamp_domain()
        if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            t = frame.get_timestamp() * 1e-3
            if math.isfinite(t) and abs(t - arrived) <= MAX_CLOCK_SKEW_S:
                return t
            if not self._warned_clock:
                self._warned_clock = True
                log.warning("%s: device stamp %.3f is %.1f s from the host clock; using "
                            "arrival time", self.name, t, t - arrived)
        return arrived  # hardware clock: not on the host's time line
