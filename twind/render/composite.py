"""Rasterizer stage 2: per-tile front-to-back alpha compositing and its backward pass (warp).

Launch shape is ``(C * tiles_per_cam, 256)`` with ``block_dim=256``: on the GPU one
thread block is one 16x16 tile, so the 32 threads of a warp read the same Gaussian
(broadcast loads) and the backward pass can sum a Gaussian's gradient over the tile
before a single set of atomics. On the CPU every thread is its own block and the
same code runs with one-element tiles.

The ``*_ordered`` / ``*_culled`` / ``*_photometric`` kernels take a tile order (tiles with
Gaussians first) so the blocks of empty tiles skip the backward; the last also makes each
pixel's photometric-loss gradient itself instead of reading a gradient image.

Per pixel the forward keeps the final transmittance and the index of the last
Gaussian that contributed; the backward walks the list back to front from there,
recovering each transmittance by division (alpha <= 0.99 keeps that stable).

Outputs (per pixel, with weights w_i = alpha_i T_i and background b):
  rgb   = sum w_i c_i + T_N b
  alpha = 1 - T_N
  depth = (sum w_i z_i + T_N z_b h) / (alpha + T_N h), h = 1 where a finite background
          depth z_b is given (an opaque layer behind the Gaussians), else 0
"""

# ruff: noqa: UP018  (warp needs float(0.0) / int(0) to make a variable mutable in loops)
from __future__ import annotations

import warp as wp

from .photometric import photometric_pixel
from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE

DEPTH_EPS = 1.0e-6  # below this total weight the expected depth is reported as 0

vec10 = wp.types.vector(length=10, dtype=wp.float32)

wp.set_module_options({"enable_backward": False})


@wp.func
def splat_sigma(m: wp.vec2, q: wp.vec3, px: float, py: float) -> float:
    """Mahalanobis half-distance of pixel centre (px, py) to a 2-D Gaussian with conic q."""
    dx = m[0] - px
    dy = m[1] - py
    return 0.5 * (q[0] * dx * dx + q[2] * dy * dy) + q[1] * dx * dy


@wp.func
def composite_pixel(
    tile: int,
    lane: int,
    tile_start: wp.array(dtype=int),
    tile_end: wp.array(dtype=int),
    vals: wp.array(dtype=int),
    xy: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    opac: wp.array(dtype=float),
    rgb: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    bg: wp.array(dtype=wp.vec3),
    bg_depth: wp.array(dtype=float),
    width: int,
    height: int,
    tiles_x: int,
    tiles_per_cam: int,
    out_rgb: wp.array(dtype=wp.vec3),
    out_alpha: wp.array(dtype=float),
    out_depth: wp.array(dtype=float),
    t_final: wp.array(dtype=float),
    last_k: wp.array(dtype=int),
):
    """Front-to-back compositing of thread ``lane``'s pixel of ``tile``."""
    c = tile // tiles_per_cam
    t = tile - c * tiles_per_cam
    ty = t // tiles_x
    px = (t - ty * tiles_x) * TILE + lane % TILE
    py = ty * TILE + lane // TILE
    if px >= width or py >= height:
        return
    pix = (c * height + py) * width + px
    fpx = float(px) + 0.5
    fpy = float(py) + 0.5
    zb = bg_depth[pix]
    T = float(1.0)
    acc = wp.vec3(0.0, 0.0, 0.0)
    accz = float(0.0)
    last = int(-1)
    for k in range(tile_start[tile], tile_end[tile]):
        p = vals[k]
        z = depth[p]
        if z > zb:
            break  # sorted by depth: everything after is behind the background layer
        sigma = splat_sigma(xy[p], conic[p], fpx, fpy)
        if sigma < 0.0:
            continue
        a = wp.min(ALPHA_MAX, opac[p] * wp.exp(-sigma))
        if a < ALPHA_MIN:
            continue
        nT = T * (1.0 - a)
        if nT < T_MIN:
            break
        wgt = a * T
        acc += wgt * rgb[p]
        accz += wgt * z
        T = nT
        last = k
    out_rgb[pix] = acc + T * bg[pix]
    out_alpha[pix] = 1.0 - T
    h = float(0.0)
    zterm = float(0.0)
    if zb < wp.inf:
        h = 1.0
        zterm = T * zb
    den = 1.0 - T + T * h
    dval = float(0.0)
    if den > DEPTH_EPS:
        dval = (accz + zterm) / den
    out_depth[pix] = dval
    t_final[pix] = T
    last_k[pix] = last


@wp.kernel
def raster_fwd_kernel(
    order: wp.array(dtype=int),
    tile_start: wp.array(dtype=int),
    tile_end: wp.array(dtype=int),
    vals: wp.array(dtype=int),
    xy: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    opac: wp.array(dtype=float),
    rgb: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    bg: wp.array(dtype=wp.vec3),
    bg_depth: wp.array(dtype=float),
    width: int,
    height: int,
    tiles_x: int,
    tiles_per_cam: int,
    out_rgb: wp.array(dtype=wp.vec3),
    out_alpha: wp.array(dtype=float),
    out_depth: wp.array(dtype=float),
    t_final: wp.array(dtype=float),
    last_k: wp.array(dtype=int),
):
    # block b draws tile order[b]: the tiles with Gaussians come first, so the long
    # lists start in the first wave and the empty tiles (a background copy) fill in
    b, lane = wp.tid()
    composite_pixel(order[b], lane, tile_start, tile_end, vals, xy, conic, opac, rgb, depth,
                    bg, bg_depth, width, height, tiles_x, tiles_per_cam, out_rgb, out_alpha,
                    out_depth, t_final, last_k)


# ---------------------------------------------------------------- backward
# One pixel's backward in functions, shared by the reference kernel (every tile) and the
# culled / fused ones, which take the tile order of ``tile_order_kernel`` (tiles with
# Gaussians first, ``num_active[0]`` of them): the blocks past that count hold no Gaussian,
# so they have nothing to differentiate and leave before any pixel load or block reduction.
@wp.func
def tile_pixel(tile: int, lane: int, width: int, height: int, tiles_x: int,
               tiles_per_cam: int):
    """Camera, pixel column and row of thread ``lane`` of ``tile``."""
    c = tile // tiles_per_cam
    t = tile - c * tiles_per_cam
    ty = t // tiles_x
    return c, (t - ty * tiles_x) * TILE + lane % TILE, ty * TILE + lane // TILE


@wp.func
def bwd_pixel_terms(T: float, grgb: wp.vec3, ga: float, gd: float, dout: float, zb: float,
                    b: wp.vec3):
    """A pixel's depth gradient ``gz``, weight-sum gradient ``gone`` and the background's
    share ``buf`` of g . (sum_j w_j f_j + T_N f_bg), from the output gradients."""
    h = float(0.0)
    zbh = float(0.0)
    if zb < wp.inf:
        h = 1.0
        zbh = zb
    den = 1.0 - T + T * h
    gz = float(0.0)
    gtot = float(0.0)
    if den > DEPTH_EPS:
        gz = gd / den
        gtot = -gd * dout / den
    gone = ga + gtot
    return gz, gone, T * (wp.dot(grgb, b) + h * (gz * zbh + gtot))


@wp.func
def bwd_splat(live: bool, p: int, fpx: float, fpy: float, xy: wp.array(dtype=wp.vec2),
              conic: wp.array(dtype=wp.vec3), opac: wp.array(dtype=float),
              rgb: wp.array(dtype=wp.vec3), depth: wp.array(dtype=float), grgb: wp.vec3,
              gz: float, gone: float, T_in: float, buf_in: float):
    """Record ``p``'s gradient terms at one pixel (``live``: it is at or before the pixel's
    last contributor), with the transmittance and the back-to-front sum updated."""
    gv = vec10()
    T = float(T_in)
    buf = float(buf_in)
    if live:
        m = xy[p]
        q = conic[p]
        sigma = splat_sigma(m, q, fpx, fpy)
        gauss = wp.exp(-sigma)
        a_raw = opac[p] * gauss
        a = wp.min(ALPHA_MAX, a_raw)
        if sigma >= 0.0 and a >= ALPHA_MIN:
            T = T / (1.0 - a)
            wgt = a * T
            fg = wp.dot(grgb, rgb[p]) + gz * depth[p] + gone
            v_a = T * fg - buf / (1.0 - a)
            buf += wgt * fg
            gv[5] = wgt * grgb[0]
            gv[6] = wgt * grgb[1]
            gv[7] = wgt * grgb[2]
            gv[8] = wgt * gz
            if a_raw < ALPHA_MAX:
                gv[9] = v_a * gauss
                v_s = -v_a * a_raw
                dx = m[0] - fpx
                dy = m[1] - fpy
                gv[0] = v_s * (q[0] * dx + q[1] * dy)
                gv[1] = v_s * (q[1] * dx + q[2] * dy)
                gv[2] = v_s * 0.5 * dx * dx
                gv[3] = v_s * dx * dy
                gv[4] = v_s * 0.5 * dy * dy
    return gv, T, buf


@wp.func
def bwd_walk(tile: int, lane: int, last: int, T_in: float, grgb: wp.vec3, gz: float,
             gone: float, buf_in: float, fpx: float, fpy: float,
             tile_start: wp.array(dtype=int), vals: wp.array(dtype=int),
             xy: wp.array(dtype=wp.vec2), conic: wp.array(dtype=wp.vec3),
             opac: wp.array(dtype=float), rgb: wp.array(dtype=wp.vec3),
             depth: wp.array(dtype=float), v_xy: wp.array(dtype=wp.vec2),
             v_conic: wp.array(dtype=wp.vec3), v_opac: wp.array(dtype=float),
             v_rgb: wp.array(dtype=wp.vec3), v_depth: wp.array(dtype=float)):
    """Walk the tile's list back to front from its last contributor, sum each record's
    gradient over the block and add it with one set of atomics (every thread of the block
    must call this: pixels outside the image pass ``last = -1``)."""
    T = float(T_in)
    buf = float(buf_in)
    k = wp.tile_max(wp.tile(last))[0]
    start = tile_start[tile]
    while k >= start:
        p = vals[k]
        gv, T, buf = bwd_splat(k <= last, p, fpx, fpy, xy, conic, opac, rgb, depth, grgb,
                               gz, gone, T, buf)
        s = wp.tile_sum(wp.tile(gv, preserve_type=True))[0]
        if lane % wp.block_dim() == 0 and wp.length_sq(s) > 0.0:
            wp.atomic_add(v_xy, p, wp.vec2(s[0], s[1]))
            wp.atomic_add(v_conic, p, wp.vec3(s[2], s[3], s[4]))
            wp.atomic_add(v_rgb, p, wp.vec3(s[5], s[6], s[7]))
            wp.atomic_add(v_depth, p, s[8])
            wp.atomic_add(v_opac, p, s[9])
        k -= 1


@wp.kernel
def raster_bwd_kernel(
    order: wp.array(dtype=int),
    num_active: wp.array(dtype=int),
    tile_start: wp.array(dtype=int),
    vals: wp.array(dtype=int),
    xy: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    opac: wp.array(dtype=float),
    rgb: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    bg: wp.array(dtype=wp.vec3),
    bg_depth: wp.array(dtype=float),
    width: int,
    height: int,
    tiles_x: int,
    tiles_per_cam: int,
    out_depth: wp.array(dtype=float),
    t_final: wp.array(dtype=float),
    last_k: wp.array(dtype=int),
    g_rgb: wp.array(dtype=wp.vec3),
    g_alpha: wp.array(dtype=float),
    g_depth: wp.array(dtype=float),
    v_xy: wp.array(dtype=wp.vec2),
    v_conic: wp.array(dtype=wp.vec3),
    v_opac: wp.array(dtype=float),
    v_rgb: wp.array(dtype=wp.vec3),
    v_depth: wp.array(dtype=float),
):
    """The compositing backward over the tiles in ``order``; blocks past ``num_active[0]``
    (tiles no Gaussian touches, when the order is culled) exit at once."""
    b, lane = wp.tid()
    if b >= num_active[0]:
        return  # the whole block: no Gaussian touches this tile
    tile = order[b]
    c, px, py = tile_pixel(tile, lane, width, height, tiles_x, tiles_per_cam)
    last = int(-1)
    T = float(1.0)
    grgb = wp.vec3(0.0, 0.0, 0.0)
    gz = float(0.0)
    gone = float(0.0)
    buf = float(0.0)
    if px < width and py < height:
        pix = (c * height + py) * width + px
        last = last_k[pix]
        T = t_final[pix]
        grgb = g_rgb[pix]
        gz, gone, buf = bwd_pixel_terms(T, grgb, g_alpha[pix], g_depth[pix], out_depth[pix],
                                        bg_depth[pix], bg[pix])
    bwd_walk(tile, lane, last, T, grgb, gz, gone, buf, float(px) + 0.5, float(py) + 0.5,
             tile_start, vals, xy, conic, opac, rgb, depth, v_xy, v_conic, v_opac, v_rgb,
             v_depth)


@wp.kernel
def raster_bwd_photometric_kernel(
    order: wp.array(dtype=int),
    num_active: wp.array(dtype=int),
    tile_start: wp.array(dtype=int),
    vals: wp.array(dtype=int),
    xy: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    opac: wp.array(dtype=float),
    rgb: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    bg: wp.array(dtype=wp.vec3),
    bg_depth: wp.array(dtype=float),
    width: int,
    height: int,
    tiles_x: int,
    tiles_per_cam: int,
    out_rgb: wp.array(dtype=wp.vec3),
    t_final: wp.array(dtype=float),
    last_k: wp.array(dtype=int),
    obs: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=float),
    gain: wp.array2d(dtype=float),
    weight: wp.array(dtype=float),
    loss_kind: int,
    huber: float,
    loss: wp.array(dtype=float),
    v_xy: wp.array(dtype=wp.vec2),
    v_conic: wp.array(dtype=wp.vec3),
    v_opac: wp.array(dtype=float),
    v_rgb: wp.array(dtype=wp.vec3),
    v_depth: wp.array(dtype=float),
):
    """The photometric loss of the rgb render and its compositing backward in one pass: a
    pixel's loss gradient is made where it is consumed (no gradient image). Every tile sums
    its pixels' loss into ``loss[c]``; only the tiles with Gaussians go on to the backward."""
    b, lane = wp.tid()
    tile = order[b]
    c, px, py = tile_pixel(tile, lane, width, height, tiles_x, tiles_per_cam)
    npix = width * height
    inside = px < width and py < height
    pix = (c * height + py) * width + px
    val = float(0.0)
    grgb = wp.vec3(0.0, 0.0, 0.0)
    if inside:
        m = mask[pix]
        val, grgb = photometric_pixel(out_rgb[pix], obs[pix], m,
                                      wp.vec3(gain[c, 0], gain[c, 1], gain[c, 2]),
                                      weight[c] * m / float(npix), loss_kind, huber)
    s = wp.tile_sum(wp.tile(val))[0]
    if lane % wp.block_dim() == 0:
        wp.atomic_add(loss, c, s / float(npix))
    if b >= num_active[0]:
        return  # the whole block: no Gaussian touches this tile
    last = int(-1)
    T = float(1.0)
    gz = float(0.0)
    gone = float(0.0)
    buf = float(0.0)
    if inside:
        last = last_k[pix]
        T = t_final[pix]
        # the loss reads rgb only: no alpha or depth gradient
        gz, gone, buf = bwd_pixel_terms(T, grgb, 0.0, 0.0, 0.0, bg_depth[pix], bg[pix])
    bwd_walk(tile, lane, last, T, grgb, gz, gone, buf, float(px) + 0.5, float(py) + 0.5,
             tile_start, vals, xy, conic, opac, rgb, depth, v_xy, v_conic, v_opac, v_rgb,
             v_depth)
