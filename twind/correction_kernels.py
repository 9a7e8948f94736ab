"""Device kernels of the visual correction's estimate: frames, posing, Adam, trust region.

They keep the whole per-iteration path of :class:`~realissim.twind.correction.VisualCorrector`
on the device (no host reads), so one tick's refinement can be captured in a CUDA graph.
Quaternions are ``wp.vec4`` in (w, x, y, z) order, as everywhere else in the twin (not
warp's (x, y, z, w) ``wp.quat``).
"""

from __future__ import annotations

import warp as wp

from .render.gaussians import _qmul_wxyz as qmul  # the one quaternion product kernel


# ---------------------------------------------------------------- rotations
@wp.func
def qrot(q: wp.vec4, v: wp.vec3) -> wp.vec3:
    """Rotate ``v`` by the unit quaternion ``q``."""
    u = wp.vec3(q[1], q[2], q[3])
    t = 2.0 * wp.cross(u, v)
    return v + q[0] * t + wp.cross(u, t)


@wp.func
def rotvec_quat(r: wp.vec3) -> wp.vec4:
    """Unit quaternion of a rotation vector."""
    a = wp.length(r)
    if a < 1.0e-12:
        return wp.vec4(1.0, 0.5 * r[0], 0.5 * r[1], 0.5 * r[2])
    s = wp.sin(0.5 * a) / a
    return wp.vec4(wp.cos(0.5 * a), s * r[0], s * r[1], s * r[2])


@wp.func
def quat_rotvec(q: wp.vec4) -> wp.vec3:
    """Rotation vector of a unit quaternion, angle in [0, pi]."""
    if q[0] < 0.0:
        q = -q
    u = wp.vec3(q[1], q[2], q[3])
    s = wp.length(u)
    if s < 1.0e-12:
        return 2.0 * u
    return (2.0 * wp.atan2(s, q[0]) / s) * u


@wp.func
def trust_clip(b: int, est_com: wp.array(dtype=wp.vec3), est_quat: wp.array(dtype=wp.vec4),
               twin_com: wp.array(dtype=wp.vec3), twin_quat: wp.array(dtype=wp.vec4),
               mask: wp.array2d(dtype=float), trust_m: float, trust_rad: float):
    """Clip body ``b``'s estimate to a ball around the twin's pose and to its DOF mask."""
    c = twin_com[b]
    qt = twin_quat[b]
    d = est_com[b] - c
    d = wp.vec3(d[0] * mask[b, 0], d[1] * mask[b, 1], d[2] * mask[b, 2])
    n = wp.length(d)
    if n > trust_m:
        d = d * (trust_m / n)
    est_com[b] = c + d
    conj = wp.vec4(qt[0], -qt[1], -qt[2], -qt[3])
    r = quat_rotvec(qmul(est_quat[b], conj))
    r = wp.vec3(r[0] * mask[b, 3], r[1] * mask[b, 4], r[2] * mask[b, 5])
    a = wp.length(r)
    if a > trust_rad:
        r = r * (trust_rad / a)
    est_quat[b] = qmul(rotvec_quat(r), qt)


# ---------------------------------------------------------------- kernels
@wp.kernel(enable_backward=False)
def frames_to_float(raw: wp.array(dtype=wp.uint8), scale: float, obs: wp.array(dtype=wp.vec3)):
    """uint8 RGB bytes (3 per pixel) to float colours in [0, 1]."""
    i = wp.tid()
    obs[i] = wp.vec3(float(raw[3 * i]) * scale, float(raw[3 * i + 1]) * scale,
                     float(raw[3 * i + 2]) * scale)


@wp.kernel(enable_backward=False)
def begin_tick(tick_in: wp.array(dtype=float), C: int, nb: int, weight: wp.array(dtype=float),
               twin_com: wp.array(dtype=wp.vec3), twin_quat: wp.array(dtype=wp.vec4),
               est_com: wp.array(dtype=wp.vec3), est_quat: wp.array(dtype=wp.vec4),
               adam_m: wp.array2d(dtype=float), adam_v: wp.array2d(dtype=float),
               mask: wp.array2d(dtype=float), trust_m: float, trust_rad: float,
               flags: wp.array(dtype=int)):
    """Unpack the tick's host input [weights C | twin COM 3nb | twin quat 4nb | init],
    (re)start the estimate from the twin when asked, and clip it to the trust region."""
    for c in range(C):
        weight[c] = tick_in[c]
    init = tick_in[C + 7 * nb] > 0.5
    flags[0] = 0
    for b in range(nb):
        o = C + 3 * b
        twin_com[b] = wp.vec3(tick_in[o], tick_in[o + 1], tick_in[o + 2])
        o = C + 3 * nb + 4 * b
        twin_quat[b] = wp.vec4(tick_in[o], tick_in[o + 1], tick_in[o + 2], tick_in[o + 3])
        if init:
            est_com[b] = twin_com[b]
            est_quat[b] = twin_quat[b]
            for k in range(6):
                adam_m[b, k] = 0.0
                adam_v[b, k] = 0.0
        trust_clip(b, est_com, est_quat, twin_com, twin_quat, mask, trust_m, trust_rad)


@wp.kernel(enable_backward=False)
def pose_gaussians(slot: wp.array(dtype=int), mean_local: wp.array(dtype=wp.vec3),
                   quat_local: wp.array(dtype=wp.vec4), est_com: wp.array(dtype=wp.vec3),
                   est_quat: wp.array(dtype=wp.vec4), means: wp.array(dtype=wp.vec3),
                   quats: wp.array(dtype=wp.vec4)):
    """World poses of the corrected bodies' Gaussians from the current estimate."""
    i = wp.tid()
    b = slot[i]
    q = est_quat[b]
    means[i] = est_com[b] + qrot(q, mean_local[i])
    quats[i] = qmul(q, quat_local[i])


@wp.kernel(enable_backward=False)
def exposure_gain(ro: wp.array2d(dtype=float), rr: wp.array2d(dtype=float),
                  gain: wp.array2d(dtype=float)):
    """Per-camera, per-channel gain that best maps the render onto the frame, clipped."""
    c, k = wp.tid()
    gain[c, k] = wp.clamp(ro[c, k] / wp.max(rr[c, k], 1.0e-9), 0.5, 2.0)


@wp.kernel(enable_backward=False)
def adam_step(grad: wp.array2d(dtype=float), mask: wp.array2d(dtype=float),
              lr: wp.array(dtype=float), b1: float, b2: float, bc1: float, bc2: float,
              adam_m: wp.array2d(dtype=float), adam_v: wp.array2d(dtype=float),
              est_com: wp.array(dtype=wp.vec3), est_quat: wp.array(dtype=wp.vec4),
              twin_com: wp.array(dtype=wp.vec3), twin_quat: wp.array(dtype=wp.vec4),
              trust_m: float, trust_rad: float, flags: wp.array(dtype=int)):
    """One Adam step on each body's (translation, rotation vector), then the trust clip;
    a non-finite gradient leaves the estimate alone and raises ``flags[0]``."""
    b = wp.tid()
    bad = int(0)  # noqa: UP018 - warp needs a typed mutable local
    for k in range(6):
        g = grad[b, k] * mask[b, k]
        if not wp.isfinite(g):
            bad = 1
    if bad != 0:
        wp.atomic_max(flags, 0, 1)
        return
    step = wp.vec3(0.0)
    rot = wp.vec3(0.0)
    for k in range(6):
        g = grad[b, k] * mask[b, k]
        m = b1 * adam_m[b, k] + (1.0 - b1) * g
        v = b2 * adam_v[b, k] + (1.0 - b2) * g * g
        adam_m[b, k] = m
        adam_v[b, k] = v
        s = float(0.0)  # noqa: UP018 - warp needs a typed mutable local
        if g != 0.0:  # a DOF without gradient does not coast on its momentum
            s = lr[k] * (m / bc1) / (wp.sqrt(v / bc2) + 1.0e-12)
        if k < 3:
            step[k] = s
        else:
            rot[k - 3] = s
    est_com[b] = est_com[b] - step
    est_quat[b] = wp.normalize(qmul(rotvec_quat(-rot), est_quat[b]))
    trust_clip(b, est_com, est_quat, twin_com, twin_quat, mask, trust_m, trust_rad)


@wp.kernel(enable_backward=False)
def pack_tick(est_com: wp.array(dtype=wp.vec3), est_quat: wp.array(dtype=wp.vec4),
              loss: wp.array(dtype=float), gain: wp.array2d(dtype=float),
              flags: wp.array(dtype=int), overflow: wp.array(dtype=int),
              overflow_static: wp.array(dtype=int), nb: int, C: int,
              out: wp.array(dtype=float)):
    """Everything the host reads per tick in one array: [est COM 3nb | est quat 4nb |
    loss C | gain 3C | non-finite flag | dynamic raster overflow | static overflow]."""
    for b in range(nb):
        for k in range(3):
            out[3 * b + k] = est_com[b][k]
        for k in range(4):
            out[3 * nb + 4 * b + k] = est_quat[b][k]
    o = 7 * nb
    for c in range(C):
        out[o + c] = loss[c]
        for k in range(3):
            out[o + C + 3 * c + k] = gain[c, k]
    out[o + 4 * C] = float(flags[0])
    out[o + 4 * C + 1] = float(overflow[0])
    out[o + 4 * C + 2] = float(overflow_static[0])
