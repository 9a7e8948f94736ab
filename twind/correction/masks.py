"""The pixels of each real camera the correction compares (the scene's masks)."""

from __future__ import annotations

import numpy as np

from ..scene import CameraMask
from .interface import CorrectionError


def camera_mask(m: CameraMask | None, width: int, height: int) -> np.ndarray:
    """(H, W) float mask of one camera: 1 where pixels are compared, 0 where left out."""
    out = np.ones((height, width), np.float32)
    if m is None:
        return out
    for u0, v0, u1, v1 in m.ignore:
        # a pixel is left out when its centre lies in the rectangle
        xs = (np.arange(width) + 0.5) / width
        ys = (np.arange(height) + 0.5) / height
        out[np.ix_((ys >= v0) & (ys < v1), (xs >= u0) & (xs < u1))] = 0.0
    if m.image is not None:
        import cv2

        img = cv2.imread(m.image, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CorrectionError(f"correction.masks: cannot read the image {m.image!r}")
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_NEAREST)
        out *= (img > 127).astype(np.float32)
    return out

