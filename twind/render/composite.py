"""Rasterizer stage 2: per-tile front-to-back alpha compositing and its backward pass (warp).

Launch shape is ``(C * tiles_per_cam, 256)`` with ``block_dim=256``: on the GPU one
thread block is one 16x16 tile, so the 32 threads of a warp read the same Gaussian
(broadcast loads) and the backward pass can sum a Gaussian's gradient over the tile
before a single set of atomics. On the CPU every thread is its own block and the
same code runs with one-element tiles.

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


@wp.kernel
def raster_fwd_kernel(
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
    tile, lane = wp.tid()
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
def raster_bwd_kernel(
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
    out_alpha: wp.array(dtype=float),
    out_depth: wp.array(dtype=float),
    t_final: wp.array(dtype=float),
    last_k: wp.array(dtype=int),
    g_rgb: wp.array(dtype=wp.vec3),
    g_alpha: wp.array(dtype=float),
    g_depth: wp.array(dtype=float),
    # gradients per record (accumulated)
    v_xy: wp.array(dtype=wp.vec2),
    v_conic: wp.array(dtype=wp.vec3),
    v_opac: wp.array(dtype=float),
    v_rgb: wp.array(dtype=wp.vec3),
    v_depth: wp.array(dtype=float),
):
    tile, lane = wp.tid()
    c = tile // tiles_per_cam
    t = tile - c * tiles_per_cam
    ty = t // tiles_x
    px = (t - ty * tiles_x) * TILE + lane % TILE
    py = ty * TILE + lane // TILE
    inside = px < width and py < height
    # Every thread of the block must reach the tile reductions below, so pixels
    # outside the image stay in the loop and contribute zeros.
    last = int(-1)
    T = float(1.0)
    grgb = wp.vec3(0.0, 0.0, 0.0)
    gz = float(0.0)  # d loss / d (sum w_i z_i + T z_b h)
    gone = float(0.0)  # d loss / d (sum w_i), both the alpha and the depth normaliser
    buf = float(0.0)  # g . (sum_{j > i} w_j f_j + T_N f_bg), filled back to front
    fpx = float(px) + 0.5
    fpy = float(py) + 0.5
    if inside:
        pix = (c * height + py) * width + px
        last = last_k[pix]
        T = t_final[pix]
        grgb = g_rgb[pix]
        zb = bg_depth[pix]
        h = float(0.0)
        zbh = float(0.0)
        if zb < wp.inf:
            h = 1.0
            zbh = zb
        den = 1.0 - T + T * h
        gtot = float(0.0)
        if den > DEPTH_EPS:
            gz = g_depth[pix] / den
            gtot = -g_depth[pix] * out_depth[pix] / den
        gone = g_alpha[pix] + gtot
        buf = T * (wp.dot(grgb, bg[pix]) + h * (gz * zbh + gtot))
    kmax = wp.tile_max(wp.tile(last))[0]
    k = kmax
    start = tile_start[tile]
    while k >= start:
        p = vals[k]
        gv = vec10()
        if k <= last:
            m = xy[p]
            q = conic[p]
            sigma = splat_sigma(m, q, fpx, fpy)
            o = opac[p]
            gauss = wp.exp(-sigma)
            a_raw = o * gauss
            a = wp.min(ALPHA_MAX, a_raw)
            if sigma >= 0.0 and a >= ALPHA_MIN:
                T = T / (1.0 - a)
                wgt = a * T
                col = rgb[p]
                z = depth[p]
                fg = wp.dot(grgb, col) + gz * z + gone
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
        s = wp.tile_sum(wp.tile(gv, preserve_type=True))[0]
        if lane % wp.block_dim() == 0 and wp.length_sq(s) > 0.0:
            wp.atomic_add(v_xy, p, wp.vec2(s[0], s[1]))
            wp.atomic_add(v_conic, p, wp.vec3(s[2], s[3], s[4]))
            wp.atomic_add(v_rgb, p, wp.vec3(s[5], s[6], s[7]))
            wp.atomic_add(v_depth, p, s[8])
            wp.atomic_add(v_opac, p, s[9])
        k -= 1
