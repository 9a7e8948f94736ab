"""The one small interface every live camera backend implements, and its errors."""

from __future__ import annotations

from typing import Protocol

import numpy as np

Capture = tuple[np.ndarray, float]  # (H, W, 3) uint8 RGB image, capture stamp (wall clock, s)


class CameraError(RuntimeError):
    """The device failed or vanished (unplugged, read timeout): close it and retry opening."""


class CameraConfigError(ValueError):
    """A camera that can never work as configured (bad path, options, missing library)."""


class EndOfStream(Exception):
    """A finite source (a video file without ``loop``) has delivered its last frame."""


class CameraSource(Protocol):
    """A camera delivering RGB frames; ``open`` may be called again after ``close``.

    ``open`` raises :class:`CameraError` when the device is absent for now (the
    grabber retries with backoff) and :class:`CameraConfigError` when retrying cannot
    help. ``read`` blocks until the next frame; it returns None when no frame came
    within the source's own timeout but the device is fine, raises
    :class:`CameraError` when the device failed, :class:`EndOfStream` at the end.
    """

    name: str  # a short description for log lines, e.g. "opencv:/dev/video0"

    def open(self) -> None:
        """Open the device (idempotent)."""
        ...

    def read(self) -> Capture | None:
        """The next frame and its capture stamp, or None if none came in time."""
        ...

    def intrinsics(self) -> np.ndarray | None:
        """Pinhole K (3x3) at the delivered resolution if the device knows it, else None."""
        ...

    def close(self) -> None:
        """Release the device (idempotent, never raises)."""
        ...


def check_image(img: object, where: str) -> np.ndarray:
    """Return ``img`` as a C-contiguous (H, W, 3) uint8 array or raise CameraError."""
    if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3:
        shape = getattr(img, "shape", None)
        raise CameraError(f"{where}: expected an HxWx3 image, got {type(img).__name__} {shape}")
    if img.dtype != np.uint8:
        raise CameraError(f"{where}: expected uint8 pixels, got {img.dtype}")
    if img.shape[0] < 1 or img.shape[1] < 1:
        raise CameraError(f"{where}: empty image {img.shape}")
    return np.ascontiguousarray(img)
