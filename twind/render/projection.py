"""Rasterizer stage 1: EWA projection of 3-D Gaussians and their tile footprints (warp).

One projected *record* per (camera, Gaussian slot): record ``p = c * gmax + j`` is
Gaussian ``world_offsets[w] + j`` of the world ``w = cam_world[c]`` that camera
``c`` looks at. A record that is culled (behind the near plane, past the far plane,
or an empty slot of a smaller world) has ``valid = 0`` and touches no tile.

``project_kernel`` is differentiable: the rasterizer's backward pass launches its
warp-generated adjoint. Everything else here is integer bookkeeping.
"""

# ruff: noqa: UP018  (warp needs float(0.0) / int(0) to make a variable mutable in loops)
from __future__ import annotations

import warp as wp

TILE = 16  # tile edge in pixels; a tile is one 256-thread block on the GPU
BLOCK = TILE * TILE
DILATION = 0.3  # px^2 added to the 2-D covariance (low-pass filter, as in 3DGS)
ALPHA_MIN = 1.0 / 255.0  # contributions below this are skipped
ALPHA_MAX = 0.99  # per-Gaussian alpha clamp
T_MIN = 1.0e-4  # a pixel stops compositing once its transmittance would drop below this
FOV_MARGIN = 0.3  # clamp x/z, y/z to the image half-width * (1 + this) for stable Jacobians
DEPTH_BITS = 32  # low bits of a sort key: quantised depth; high bits: global tile id
_KEY_SHIFT = 4294967296  # 2 ** DEPTH_BITS

mat23 = wp.types.matrix(shape=(2, 3), dtype=wp.float32)

wp.set_module_options({"enable_backward": False})


@wp.func
def quat_wxyz_to_mat(q: wp.vec4) -> wp.mat33:
    """Rotation matrix of a (w, x, y, z) quaternion; normalises it first."""
    n = wp.max(wp.length(q), 1.0e-12)
    w = q[0] / n
    x = q[1] / n
    y = q[2] / n
    z = q[3] / n
    return wp.mat33(
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )


@wp.kernel(enable_backward=True)
def project_kernel(
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
    colors: wp.array(dtype=wp.vec3),
    viewmats: wp.array(dtype=wp.mat44),
    Ks: wp.array(dtype=wp.mat33),
    cam_world: wp.array(dtype=int),
    world_offsets: wp.array(dtype=int),
    gmax: int,
    width: int,
    height: int,
    near: float,
    far: float,
    # outputs, one per record
    xy: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    opac: wp.array(dtype=float),
    rgb: wp.array(dtype=wp.vec3),
    valid: wp.array(dtype=int),
):
    c, j = wp.tid()
    p = c * gmax + j
    w = cam_world[c]
    g0 = world_offsets[w]
    n = world_offsets[w + 1] - g0
    ok = int(0)
    out_xy = wp.vec2(0.0, 0.0)
    out_conic = wp.vec3(0.0, 0.0, 0.0)
    out_depth = float(0.0)
    out_opac = float(0.0)
    out_rgb = wp.vec3(0.0, 0.0, 0.0)
    if j < n:
        g = g0 + j
        V = viewmats[c]
        m = means[g]
        x = V[0, 0] * m[0] + V[0, 1] * m[1] + V[0, 2] * m[2] + V[0, 3]
        y = V[1, 0] * m[0] + V[1, 1] * m[1] + V[1, 2] * m[2] + V[1, 3]
        z = V[2, 0] * m[0] + V[2, 1] * m[1] + V[2, 2] * m[2] + V[2, 3]
        if z >= near and z <= far:
            K = Ks[c]
            fx = K[0, 0]
            fy = K[1, 1]
            cx = K[0, 2]
            cy = K[1, 2]
            R = quat_wxyz_to_mat(quats[g])
            s = scales[g]
            M = R * wp.diag(s)
            Wc = wp.mat33(V[0, 0], V[0, 1], V[0, 2], V[1, 0], V[1, 1], V[1, 2],
                          V[2, 0], V[2, 1], V[2, 2])
            A = Wc * M
            cov_c = A * wp.transpose(A)
            # Off-screen centres get the Jacobian of a point just outside the image,
            # otherwise x/z grows without bound and the 2-D footprint explodes.
            mx = FOV_MARGIN * 0.5 * float(width) / fx
            my = FOV_MARGIN * 0.5 * float(height) / fy
            u = wp.clamp(x / z, -cx / fx - mx, (float(width) - cx) / fx + mx)
            v = wp.clamp(y / z, -cy / fy - my, (float(height) - cy) / fy + my)
            J = mat23(fx / z, 0.0, -fx * u / z, 0.0, fy / z, -fy * v / z)
            cov2 = J * cov_c * wp.transpose(J)
            a = cov2[0, 0] + DILATION
            b = cov2[0, 1]
            d = cov2[1, 1] + DILATION
            det = a * d - b * b
            if det > 0.0:
                out_conic = wp.vec3(d / det, -b / det, a / det)
                out_xy = wp.vec2(fx * x / z + cx, fy * y / z + cy)
                out_depth = z
                out_opac = opacities[g]
                out_rgb = colors[g]
                ok = 1
    xy[p] = out_xy
    conic[p] = out_conic
    depth[p] = out_depth
    opac[p] = out_opac
    rgb[p] = out_rgb
    valid[p] = ok


@wp.kernel
def footprint_kernel(
    xy: wp.array(dtype=wp.vec2),
    conic: wp.array(dtype=wp.vec3),
    opac: wp.array(dtype=float),
    valid: wp.array(dtype=int),
    width: int,
    height: int,
    tiles_x: int,
    tiles_y: int,
    rect: wp.array(dtype=wp.vec4i),
    ntiles: wp.array(dtype=int),
):
    """Tile rectangle of every record: exactly the pixels where alpha can reach 1/255."""
    p = wp.tid()
    count = int(0)
    r = wp.vec4i(0, 0, -1, -1)
    o = opac[p]
    if valid[p] != 0 and o >= ALPHA_MIN:
        # alpha = min(0.99, o exp(-sigma)) >= 1/255  <=>  sigma <= ln(255 o): an ellipse
        # whose axis-aligned half-extents are sqrt(2 ln(255 o) Sigma_xx), sqrt(.. Sigma_yy).
        t = wp.log(o / ALPHA_MIN)
        q = conic[p]
        det = q[0] * q[2] - q[1] * q[1]
        if det > 0.0:
            ex = wp.sqrt(2.0 * t * q[2] / det) * 1.001 + 0.01
            ey = wp.sqrt(2.0 * t * q[0] / det) * 1.001 + 0.01
            m = xy[p]
            # pixel i has its centre at i + 0.5; keep the float range bounded before
            # converting, a far-off Gaussian can have a huge extent
            fx0 = wp.clamp(m[0] - ex - 0.5, -2.0, float(width) + 2.0)
            fx1 = wp.clamp(m[0] + ex - 0.5, -2.0, float(width) + 2.0)
            fy0 = wp.clamp(m[1] - ey - 0.5, -2.0, float(height) + 2.0)
            fy1 = wp.clamp(m[1] + ey - 0.5, -2.0, float(height) + 2.0)
            px0 = wp.max(int(wp.ceil(fx0)), 0)
            px1 = wp.min(int(wp.floor(fx1)), width - 1)
            py0 = wp.max(int(wp.ceil(fy0)), 0)
            py1 = wp.min(int(wp.floor(fy1)), height - 1)
            if px0 <= px1 and py0 <= py1:
                r = wp.vec4i(px0 // TILE, py0 // TILE, px1 // TILE, py1 // TILE)
                count = (r[2] - r[0] + 1) * (r[3] - r[1] + 1)
    rect[p] = r
    ntiles[p] = count


@wp.kernel
def emit_kernel(
    rect: wp.array(dtype=wp.vec4i),
    ntiles: wp.array(dtype=int),
    offsets: wp.array(dtype=int),
    depth: wp.array(dtype=float),
    gmax: int,
    tiles_x: int,
    tiles_per_cam: int,
    near: float,
    far: float,
    capacity: int,
    keys: wp.array(dtype=wp.int64),
    vals: wp.array(dtype=int),
    overflow: wp.array(dtype=int),
):
    """One (tile | depth) sort key per record-tile overlap; ``offsets`` is the inclusive scan."""
    p = wp.tid()
    n = ntiles[p]
    if n == 0:
        return
    k = offsets[p] - n
    c = p // gmax
    u = wp.clamp((depth[p] - near) / (far - near), 0.0, 1.0)
    dq = wp.int64(float(u) * 2147483520.0)  # < 2^31, exact in float32
    r = rect[p]
    for ty in range(r[1], r[3] + 1):
        for tx in range(r[0], r[2] + 1):
            if k < capacity:
                tile = c * tiles_per_cam + ty * tiles_x + tx
                keys[k] = wp.int64(tile) * wp.int64(_KEY_SHIFT) + dq
                vals[k] = p
            else:
                overflow[0] = 1
            k += 1


@wp.kernel
def pad_keys_kernel(offsets: wp.array(dtype=int), last: int, sentinel: wp.int64,
                    keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=int)):
    """Fill unused key slots with a key past every tile so a fixed-size sort leaves them last."""
    k = wp.tid()
    if k >= offsets[last]:
        keys[k] = sentinel
        vals[k] = 0


@wp.kernel
def tile_ranges_kernel(keys: wp.array(dtype=wp.int64), offsets: wp.array(dtype=int), last: int,
                       capacity: int, ntiles_total: int, tile_start: wp.array(dtype=int),
                       tile_end: wp.array(dtype=int), active: wp.array(dtype=int)):
    """[start, end) of every tile's run in the sorted keys (tiles left zeroed are empty), and
    a mark on every tile with a run (``active`` zeroed before: the scan that orders the
    tiles reads it)."""
    k = wp.tid()
    n = wp.min(offsets[last], capacity)
    if k >= n:
        return
    t = int(keys[k] // wp.int64(_KEY_SHIFT))
    if t >= ntiles_total:
        return
    if k == 0:
        tile_start[t] = 0
        active[t] = 1
    else:
        tp = int(keys[k - 1] // wp.int64(_KEY_SHIFT))
        if tp != t:
            tile_start[t] = k
            tile_end[tp] = k
            active[t] = 1
    if k == n - 1:
        tile_end[t] = n


@wp.kernel
def tile_order_kernel(active: wp.array(dtype=int), scan: wp.array(dtype=int), ntiles: int,
                      order: wp.array(dtype=int)):
    """A stable partition of the tiles, those with a run first: ``scan`` is the inclusive
    scan of ``active``, so ``scan[ntiles - 1]`` tiles are active."""
    t = wp.tid()
    if active[t] != 0:
        order[scan[t] - 1] = t
    else:
        order[scan[ntiles - 1] + t - scan[t]] = t
