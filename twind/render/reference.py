"""Dense torch reference of the rasterizer: every Gaussian against every pixel, same math.

No tiles, no sort keys, no hand-written gradients: the projection, the depth sort
and the compositing are plain tensor code, and autograd gives the gradients. It
is the oracle the warp rasterizer is tested against, so it favours obviousness
over speed (memory is C x H x W x G).
"""

from __future__ import annotations

import torch

from .projection import ALPHA_MAX, ALPHA_MIN, DILATION, FOV_MARGIN, T_MIN

DEPTH_EPS = 1.0e-6


def quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """(G, 4) (w, x, y, z) quaternions, normalised here, to (G, 3, 3) rotations."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


def project(means, quats, scales, viewmat, K, width: int, height: int, near: float, far: float):
    """EWA projection for one camera: (xy (G,2), conic (G,3), depth (G,), valid (G,))."""
    pc = means @ viewmat[:3, :3].T + viewmat[:3, 3]
    x, y, z = pc.unbind(-1)
    valid = (z >= near) & (z <= far)
    zs = torch.where(valid, z, torch.ones_like(z))  # keep culled ones finite
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    M = quat_to_mat(quats) * scales[:, None, :]
    A = viewmat[:3, :3] @ M
    cov_c = A @ A.transpose(1, 2)
    mx = FOV_MARGIN * 0.5 * width / fx
    my = FOV_MARGIN * 0.5 * height / fy
    u = torch.minimum(torch.maximum(x / zs, -cx / fx - mx), (width - cx) / fx + mx)
    v = torch.minimum(torch.maximum(y / zs, -cy / fy - my), (height - cy) / fy + my)
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * u / zs, zero, fy / zs, -fy * v / zs], -1)
    J = J.reshape(-1, 2, 3)
    cov2 = J @ cov_c @ J.transpose(1, 2)
    a = cov2[:, 0, 0] + DILATION
    b = cov2[:, 0, 1]
    d = cov2[:, 1, 1] + DILATION
    det = a * d - b * b
    valid = valid & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    conic = torch.stack([d / det, -b / det, a / det], -1)
    xy = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    return xy, conic, z, valid


def rasterize_reference(means, quats, scales, opacities, colors, viewmats, Ks, width: int,
                        height: int, background=None, near: float = 0.01, far: float = 100.0,
                        background_depth=None):
    """Dense render of (C, H, W, 3) rgb, (C, H, W) alpha, (C, H, W) depth; differentiable."""
    C = viewmats.shape[0]
    dev, dt = means.device, means.dtype
    if background is None:
        background = torch.zeros(3, dtype=dt, device=dev)
    background = torch.as_tensor(background, dtype=dt, device=dev)
    if background.shape == (3,):
        background = background.expand(C, 3)
    if background.shape == (C, 3):
        background = background[:, None, None, :].expand(C, height, width, 3)
    jj, ii = torch.meshgrid(torch.arange(height, dtype=dt, device=dev),
                            torch.arange(width, dtype=dt, device=dev), indexing="ij")
    pix = torch.stack([ii + 0.5, jj + 0.5], -1).reshape(-1, 2)  # (HW, 2)
    rgbs, alphas, depths = [], [], []
    for c in range(C):
        xy, conic, z, valid = project(means, quats, scales, viewmats[c], Ks[c], width, height,
                                      near, far)
        idx = torch.nonzero(valid).squeeze(1)
        order = torch.sort(z[idx], stable=True).indices
        idx = idx[order]
        xy, conic, z = xy[idx], conic[idx], z[idx]
        op, col = opacities[idx], colors[idx]
        dxy = xy[None, :, :] - pix[:, None, :]  # (HW, G', 2)
        dx, dy = dxy[..., 0], dxy[..., 1]
        sigma = 0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) + conic[:, 1] * dx * dy
        alpha = torch.clamp(op * torch.exp(-sigma), max=ALPHA_MAX)
        keep = (sigma >= 0) & (alpha >= ALPHA_MIN)
        if background_depth is not None:
            zb = torch.as_tensor(background_depth[c], dtype=dt, device=dev).reshape(-1, 1)
            keep = keep & (z[None, :] <= zb)
        alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
        with torch.no_grad():  # compositing stops once transmittance would drop below T_MIN
            alive = torch.cumprod(1 - alpha, dim=1) >= T_MIN
        alpha = torch.where(alive, alpha, torch.zeros_like(alpha))
        one_minus = 1 - alpha
        T_incl = torch.cumprod(one_minus, dim=1)
        T_excl = torch.cat([torch.ones_like(T_incl[:, :1]), T_incl[:, :-1]], 1)
        w = alpha * T_excl
        T_N = T_incl[:, -1] if T_incl.shape[1] else torch.ones(pix.shape[0], dtype=dt, device=dev)
        bg = background[c].reshape(-1, 3)
        rgb = w @ col + T_N[:, None] * bg
        acc_z = w @ z
        a_out = 1 - T_N
        if background_depth is not None:
            zb = torch.as_tensor(background_depth[c], dtype=dt, device=dev).reshape(-1)
            h = torch.isfinite(zb).to(dt)
            acc_z = acc_z + T_N * torch.where(h > 0, zb, torch.zeros_like(zb))
            den = a_out + T_N * h
        else:
            den = a_out
        ok = den > DEPTH_EPS
        depth = torch.where(ok, acc_z / torch.where(ok, den, torch.ones_like(den)),
                            torch.zeros_like(den))
        rgbs.append(rgb.reshape(height, width, 3))
        alphas.append(a_out.reshape(height, width))
        depths.append(depth.reshape(height, width))
    return torch.stack(rgbs), torch.stack(alphas), torch.stack(depths)
