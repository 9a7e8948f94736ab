"""Device kernels of the visual correction's estimate: frames, posing, Adam, trust region.

They keep the whole per-iteration path of the correction's estimator
(:class:`~realissim.twind.correction.estimator.PoseEstimator`) on the device (no host
reads), so one tick's refinement can be captured in a CUDA graph.
Quaternions are ``wp.vec4`` in (w, x, y, z) order, as everywhere else in the twin (not
warp's (x, y, z, w) ``wp.quat``).
"""

from __future__ import annotations

import warp as wp

from ..render.gaussians import _qmul_wxyz as qmul  # the one quaternion product kernel
from ..render.photometric import photometric_pixel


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
@wp.func
def layer_depth_and_mask(i: int, alpha: wp.array(dtype=float), depth: wp.array(dtype=float),
                         user_mask: wp.array(dtype=float), bg_depth: wp.array(dtype=float),
                         mask: wp.array(dtype=float)):
    """The static layer's depth and compared-pixel mask at pixel ``i``."""
    # pixels the scene's Gaussians do not cover (beyond the table) are not compared:
    # the twin has no model of what is there; nor are those the scene's masks leave out
    if alpha[i] > 0.5:
        bg_depth[i] = depth[i]
        mask[i] = user_mask[i]
    else:
        bg_depth[i] = wp.inf
        mask[i] = 0.0


@wp.kernel(enable_backward=False)
def static_layer(rgb: wp.array(dtype=wp.vec3), alpha: wp.array(dtype=float),
                  depth: wp.array(dtype=float), user_mask: wp.array(dtype=float),
                  bg: wp.array(dtype=wp.vec3), bg_depth: wp.array(dtype=float),
                  mask: wp.array(dtype=float)):
    i = wp.tid()
    bg[i] = rgb[i]
    layer_depth_and_mask(i, alpha, depth, user_mask, bg_depth, mask)


@wp.kernel(enable_backward=False)
def static_layer_refined(rgb: wp.array(dtype=wp.vec3), alpha: wp.array(dtype=float),
                          depth: wp.array(dtype=float), user_mask: wp.array(dtype=float),
                          base: wp.array(dtype=wp.vec3), resid: wp.array(dtype=wp.vec3),
                          bg: wp.array(dtype=wp.vec3), bg_depth: wp.array(dtype=float),
                          mask: wp.array(dtype=float)):
    """``static_layer`` plus the learnt colour residual of each pixel (online refinement)."""
    i = wp.tid()
    c = rgb[i]
    d = c - base[i]
    if wp.max(wp.abs(d[0]), wp.max(wp.abs(d[1]), wp.abs(d[2]))) > 0.02:
        # the static render changed here (the robot moved): what was learnt is stale
        resid[i] = wp.vec3(0.0)
    base[i] = c
    bg[i] = c + resid[i]
    layer_depth_and_mask(i, alpha, depth, user_mask, bg_depth, mask)


@wp.kernel(enable_backward=False)
def robot_cover_rows(cover: wp.array(dtype=wp.vec3), W: int, r: int,
                     out: wp.array(dtype=float)):
    """Horizontal pass of the arm's dilated coverage: 1 where the drawn arm (``cover``'s
    first channel over 0.25) lies within ``r`` pixels along the row."""
    i = wp.tid()
    x = i % W
    hit = float(0.0)  # noqa: UP018 - a warp variable the loop assigns
    for dx in range(-r, r + 1):
        xx = x + dx
        if xx >= 0 and xx < W:
            if cover[i + dx][0] > 0.25:
                hit = 1.0
    out[i] = hit


@wp.kernel(enable_backward=False)
def robot_margin_mask(rows: wp.array(dtype=float), W: int, H: int, r: int,
                      mask: wp.array(dtype=float)):
    """Vertical pass: pixels within ``r`` of the drawn arm (a square) leave the mask."""
    i = wp.tid()
    y = (i // W) % H
    for dy in range(-r, r + 1):
        yy = y + dy
        if yy >= 0 and yy < H:
            if rows[i + dy * W] > 0.0:
                mask[i] = 0.0


DRIFT_MAX = wp.constant(0.08)  # colour difference (0..1) the refinement still learns


@wp.kernel(enable_backward=False)
def refine_background(obs: wp.array(dtype=wp.vec3), alpha_dyn: wp.array(dtype=float),
                      mask: wp.array(dtype=float), gain: wp.array2d(dtype=float),
                      weight: wp.array(dtype=float), npix: int, rate: float,
                      base: wp.array(dtype=wp.vec3), resid: wp.array(dtype=wp.vec3),
                      bg: wp.array(dtype=wp.vec3)):
    """Move the static layer's colour a step toward a fresh camera's exposure-compensated
    image where no corrected body is drawn and the two differ by less than ``DRIFT_MAX``
    (lighting drifts slowly; a larger difference is something else, the tracked object
    itself where the estimate is not yet, and must not become background); the residual
    is bounded (+-0.5)."""
    i = wp.tid()
    c = i // npix
    if weight[c] <= 0.0 or mask[i] <= 0.0 or alpha_dyn[i] > 1.0e-3:
        return
    o = obs[i]
    t = wp.vec3(o[0] / gain[c, 0], o[1] / gain[c, 1], o[2] / gain[c, 2])
    e = t - bg[i]
    if wp.max(wp.abs(e[0]), wp.max(wp.abs(e[1]), wp.abs(e[2]))) > DRIFT_MAX:
        return
    r = resid[i] + rate * e
    r = wp.vec3(wp.clamp(r[0], -0.5, 0.5), wp.clamp(r[1], -0.5, 0.5), wp.clamp(r[2], -0.5, 0.5))
    resid[i] = r
    bg[i] = base[i] + r


# Per-camera sums (exposure fit, loss) are reduced by REDUCE_THREADS threads per camera,
# each looping over its share of the pixels: one atomic per thread instead of one per
# pixel, which serialized on a handful of addresses (2.8 ms per tick on an H100).
REDUCE_THREADS = 1024


@wp.kernel(enable_backward=False)
def gain_sums(render: wp.array(dtype=wp.vec3), obs: wp.array(dtype=wp.vec3), npix: int,
               mask: wp.array(dtype=float), ro: wp.array2d(dtype=float),
               rr: wp.array2d(dtype=float)):
    c, t = wp.tid()
    s_ro = wp.vec3(0.0)
    s_rr = wp.vec3(0.0)
    i = t
    while i < npix:
        k = c * npix + i
        r = render[k] * mask[k]
        s_ro += wp.cw_mul(r, obs[k])
        s_rr += wp.cw_mul(r, r)
        i += REDUCE_THREADS
    for j in range(3):
        wp.atomic_add(ro, c, j, s_ro[j])
        wp.atomic_add(rr, c, j, s_rr[j])


@wp.kernel(enable_backward=False)
def photometric(render: wp.array(dtype=wp.vec3), obs: wp.array(dtype=wp.vec3), npix: int,
                 mask: wp.array(dtype=float), gain: wp.array2d(dtype=float),
                 weight: wp.array(dtype=float), loss_kind: int, huber: float,
                 grad: wp.array(dtype=wp.vec3), loss: wp.array(dtype=float)):
    """Loss per camera and its gradient image (the unfused path; the fused one computes
    both in ``Rasterizer.backward_photometric``)."""
    c, t = wp.tid()
    total = float(0.0)  # noqa: UP018 - warp needs a typed mutable local
    a = wp.vec3(gain[c, 0], gain[c, 1], gain[c, 2])
    i = t
    while i < npix:
        k = c * npix + i
        m = mask[k]
        val, g = photometric_pixel(render[k], obs[k], m, a, weight[c] * m / float(npix),
                                   loss_kind, huber)
        total += val
        grad[k] = g
        i += REDUCE_THREADS
    wp.atomic_add(loss, c, total / float(npix))


@wp.kernel(enable_backward=False)
def pose_grad(gid_body: wp.array(dtype=int), means: wp.array(dtype=wp.vec3),
               quats: wp.array(dtype=wp.vec4), g_means: wp.array(dtype=wp.vec3),
               g_quats: wp.array(dtype=wp.vec4), com: wp.array(dtype=wp.vec3),
               out: wp.array2d(dtype=float)):
    """d loss / d (translation, rotation vector) of each corrected body about its COM."""
    i = wp.tid()
    b = gid_body[i]
    gm = g_means[i]
    r = means[i] - com[b]
    gt = wp.cross(r, gm)
    q = quats[i]
    gq = g_quats[i]
    # d q / d theta_k = 0.5 * (0, e_k) (x) q, for a left perturbation exp(theta) (x) q
    gt += 0.5 * wp.vec3(
        gq[0] * (-q[1]) + gq[1] * q[0] + gq[2] * q[3] + gq[3] * (-q[2]),
        gq[0] * (-q[2]) + gq[1] * (-q[3]) + gq[2] * q[0] + gq[3] * q[1],
        gq[0] * (-q[3]) + gq[1] * q[2] + gq[2] * (-q[1]) + gq[3] * q[0])
    for k in range(3):
        wp.atomic_add(out, b, k, gm[k])
        wp.atomic_add(out, b, 3 + k, gt[k])


@wp.kernel(enable_backward=False)
def frames_to_float(raw: wp.array(dtype=wp.uint8), scale: float, obs: wp.array(dtype=wp.vec3)):
    """uint8 RGB bytes (3 per pixel) to float colours in [0, 1]."""
    i = wp.tid()
    obs[i] = wp.vec3(float(raw[3 * i]) * scale, float(raw[3 * i + 1]) * scale,
                     float(raw[3 * i + 2]) * scale)


@wp.kernel(enable_backward=False)
def begin_tick(tick_in: wp.array(dtype=float), C: int, nb: int, o_com: int, o_quat: int,
               o_init: int, weight: wp.array(dtype=float),
               twin_com: wp.array(dtype=wp.vec3), twin_quat: wp.array(dtype=wp.vec4),
               est_com: wp.array(dtype=wp.vec3), est_quat: wp.array(dtype=wp.vec4),
               adam_m: wp.array2d(dtype=float), adam_v: wp.array2d(dtype=float),
               mask: wp.array2d(dtype=float), trust_m: float, trust_rad: float,
               flags: wp.array(dtype=int)):
    """Unpack the tick's host input (weights at 0, twin COM at ``o_com``, twin quat at
    ``o_quat``, init flag at ``o_init``: ``estimator.InputLayout``), (re)start the estimate
    from the twin when asked, and clip it to the trust region."""
    for c in range(C):
        weight[c] = tick_in[c]
    init = tick_in[o_init] > 0.5
    flags[0] = 0
    for b in range(nb):
        o = o_com + 3 * b
        twin_com[b] = wp.vec3(tick_in[o], tick_in[o + 1], tick_in[o + 2])
        o = o_quat + 4 * b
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
              overflow_static: wp.array(dtype=int), nb: int, C: int, o_com: int, o_quat: int,
              o_loss: int, o_gain: int, o_flags: int, out: wp.array(dtype=float)):
    """Everything the host reads per tick in one array, at the offsets of
    ``estimator.OutputLayout``: estimate COM and quat, loss and gain per camera, then the
    non-finite flag and the dynamic and static raster overflows."""
    for b in range(nb):
        for k in range(3):
            out[o_com + 3 * b + k] = est_com[b][k]
        for k in range(4):
            out[o_quat + 4 * b + k] = est_quat[b][k]
    for c in range(C):
        out[o_loss + c] = loss[c]
        for k in range(3):
            out[o_gain + 3 * c + k] = gain[c, k]
    out[o_flags] = float(flags[0])
    out[o_flags + 1] = float(overflow[0])
    out[o_flags + 2] = float(overflow_static[0])
