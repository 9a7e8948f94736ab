"""OpenCV capture: a device index (V4L2/USB webcam) or a video file paced at its own fps."""

from __future__ import annotations

import logging
import math
import os
import time

import cv2
import numpy as np

from .base import CameraConfigError, CameraError, Capture, EndOfStream, check_image

log = logging.getLogger("realissim.camera.opencv")
DEFAULT_FILE_FPS = 30.0  # for files whose container does not say


class OpenCVSource:
    """``cv2.VideoCapture`` on a device index or a video file path.

    A device delivers frames as fast as it captures them, stamped on the host right
    after ``grab()`` returns (before decoding). A file is paced at its fps (or
    ``fps``), each frame stamped when it is handed out; with ``loop`` the file is
    closed and opened again at its end, so a file that was replaced or moved away
    behaves like a camera that was unplugged.
    """

    def __init__(self, device: int | str, width: int | None = None, height: int | None = None,
                 fps: float | None = None, loop: bool = False):
        if isinstance(device, bool) or not isinstance(device, int | str):
            raise CameraConfigError(f"opencv device must be an index or a path, got {device!r}")
        if isinstance(device, int) and device < 0:
            raise CameraConfigError(f"opencv device index must be >= 0, got {device}")
        for what, v in (("width", width), ("height", height)):
            if v is not None and v < 1:
                raise CameraConfigError(f"opencv {what} must be >= 1, got {v}")
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise CameraConfigError(f"opencv fps must be > 0, got {fps}")
        self.device = device
        self.is_file = isinstance(device, str) and "://" not in device
        self.name = f"opencv:{device}"
        self._size = (width, height)
        self._fps_arg = fps
        self.loop = bool(loop)
        self.fps = 0.0  # frames per second being paced (files) or reported (devices)
        self.frame_count = 0  # frames in the file (0: unknown or a device)
        self._cap: cv2.VideoCapture | None = None
        self._index = 0  # frames handed out since the file was (re)opened
        self._t0 = 0.0  # pacing origin (monotonic)
        self._paced = 0  # frames paced since _t0

    # ------------------------------------------------------------ CameraSource
    def open(self) -> None:
        """Open the device or file; CameraError if it is not there (yet)."""
        if self._cap is not None:
            return
        if self.is_file and not os.path.isfile(self.device):
            raise CameraError(f"{self.name}: no such video file")
        cap = cv2.VideoCapture(self.device)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{self.name}: cv2.VideoCapture could not open it")
        w, h = self._size
        if not self.is_file:
            if w:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
            if h:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
            if self._fps_arg:
                cap.set(cv2.CAP_PROP_FPS, self._fps_arg)
        fps = cap.get(cv2.CAP_PROP_FPS)
        if self.is_file:
            self.fps = self._fps_arg or (fps if math.isfinite(fps) and fps > 0
                                         else DEFAULT_FILE_FPS)
            n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
            self.frame_count = int(n) if math.isfinite(n) and n > 0 else 0
        else:
            self.fps = fps if math.isfinite(fps) and fps > 0 else 0.0
        self._cap = cap
        self._index = 0
        self._t0, self._paced = time.monotonic(), 0
        log.info("%s open: %s fps%s", self.name, f"{self.fps:.1f}" if self.fps else "?",
                 f", {self.frame_count} frames" if self.frame_count else "")

    def read(self) -> Capture:
        """The next frame (files: at its due time); CameraError if the device failed."""
        if self._cap is None:
            raise CameraError(f"{self.name}: not open")
        if self.is_file:
            self._wait_due()
        if not self._cap.grab():
            self._on_grab_failed()  # raises, or reopened a looping file
            if not self._cap.grab():
                raise CameraError(f"{self.name}: no frame right after reopening")
        stamp = time.time()
        ok, bgr = self._cap.retrieve()
        if not ok or bgr is None:
            raise CameraError(f"{self.name}: could not decode frame {self._index}")
        if bgr.ndim == 2:  # a grey camera
            bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
        img = check_image(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.name)
        self._index += 1
        self._paced += 1
        return img, stamp

    def intrinsics(self) -> np.ndarray | None:
        """OpenCV cannot tell a camera's intrinsics: always None."""
        return None

    def close(self) -> None:
        """Release the capture."""
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except cv2.error as e:  # a vanished device may fail to release cleanly
                log.debug("%s: release failed: %s", self.name, e)

    # ------------------------------------------------------------ internals
    def _wait_due(self) -> None:
        due = self._t0 + self._paced / self.fps
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        elif now - due > 1.0:  # far behind (a stall): restart the schedule, don't burst
            self._t0, self._paced = now, 0

    def _on_grab_failed(self) -> None:
        if not self.is_file:
            raise CameraError(f"{self.name}: read failed (unplugged?)")
        if self.frame_count and self._index < self.frame_count - 1:
            raise CameraError(f"{self.name}: read failed at frame {self._index} of "
                              f"{self.frame_count}")
        if not self.loop:
            raise EndOfStream(f"{self.name}: end of file after {self._index} frames")
        # Loop by reopening: the same path as a reconnect, so a file that is gone fails here.
        t0, paced = self._t0, self._paced
        self.close()
        self.open()
        self._t0, self._paced = t0, paced  # keep the pace across the seam
