"""The photometric loss of one pixel (warp), shared by the separate loss kernel of the
correction and the rasterizer's fused compositing backward, so the two paths compute the
same numbers."""

from __future__ import annotations

import warp as wp


@wp.func
def photometric_pixel(r: wp.vec3, o: wp.vec3, m: float, a: wp.vec3, w: float, loss_kind: int,
                      huber: float):
    """Masked loss of render ``r`` (after the per-channel gain ``a``) against frame ``o``,
    summed over the channels, and its gradient d loss / d r scaled by ``w``.

    ``m`` is the pixel's mask, ``w`` the camera's weight times ``m`` over the pixel count;
    ``loss_kind`` 0 L1, 1 L2, 2 Huber (the codes of ``PoseEstimator.LOSSES``)."""
    total = float(0.0)  # noqa: UP018 - warp needs a typed mutable local
    g = wp.vec3(0.0)
    for j in range(3):
        e = a[j] * r[j] - o[j]
        if loss_kind == 0:  # L1
            total += m * wp.abs(e)
            g[j] = a[j] * wp.sign(e)
        elif loss_kind == 1:  # L2
            total += m * e * e
            g[j] = 2.0 * a[j] * e
        else:  # Huber
            if wp.abs(e) < huber:
                total += m * 0.5 * e * e / huber
                g[j] = a[j] * e / huber
            else:
                total += m * (wp.abs(e) - 0.5 * huber)
                g[j] = a[j] * wp.sign(e)
    return total, g * w
