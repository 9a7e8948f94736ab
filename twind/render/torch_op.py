"""torch.autograd wrapper of the warp rasterizer (imported only when torch tensors are used)."""

from __future__ import annotations

import contextlib

import numpy as np
import torch
import warp as wp

from .rasterizer import Rasterizer, RasterizerError, check_shapes


def _wp_device(t: torch.Tensor) -> str:
    return "cpu" if t.device.type == "cpu" else f"cuda:{t.device.index or 0}"


def _stream(t: torch.Tensor):
    """Run warp on torch's current CUDA stream, so neither side reads the other's unfinished
    work; a no-op context on the CPU."""
    if t.device.type == "cuda":
        return wp.ScopedStream(wp.stream_from_torch(t.device))
    return contextlib.nullcontext()


def _to_wp(t: torch.Tensor, dtype) -> wp.array:
    return wp.from_torch(t.detach().to(torch.float32).contiguous(), dtype=dtype)


class _RasterizeFn(torch.autograd.Function):
    """Forward and backward through one :class:`Rasterizer` made for this call."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                background, background_depth, near, far, world_offsets, cam_world):
        G, C = check_shapes(means, quats, scales, opacities, colors, viewmats, Ks, width, height)
        for name, t in (("means", means), ("quats", quats), ("scales", scales),
                        ("opacities", opacities), ("colors", colors)):
            if not torch.isfinite(t).all():
                raise RasterizerError(f"{name}: must be finite")
        wp.init()
        dev = _wp_device(means)
        # A fresh rasterizer per call: its buffers hold what this call's backward needs,
        # so several renders can be in flight before one backward.
        bg = None if background is None else torch.as_tensor(background).detach().cpu().numpy()
        bgd = (None if background_depth is None
               else torch.as_tensor(background_depth).detach().cpu().numpy())
        with _stream(means):
            r = Rasterizer(G, C, width, height, device=dev, world_offsets=world_offsets,
                           cam_world=cam_world, near=near, far=far)
            r.set_cameras(viewmats.detach().cpu().numpy(), Ks.detach().cpu().numpy())
            r.set_background(bg, bgd)
            inputs = (_to_wp(means, wp.vec3), _to_wp(quats, wp.vec4), _to_wp(scales, wp.vec3),
                      _to_wp(opacities, wp.float32), _to_wp(colors, wp.vec3))
            rgb, alpha, depth = r.forward(*inputs)
            out = (wp.to_torch(rgb).reshape(C, height, width, 3).clone(),
                   wp.to_torch(alpha).clone(), wp.to_torch(depth).clone())
        ctx.r, ctx.inputs, ctx.dtype, ctx.like = r, inputs, means.dtype, means
        return tuple(o.to(means.dtype) for o in out)

    @staticmethod
    def backward(ctx, g_rgb, g_alpha, g_depth):
        r: Rasterizer = ctx.r
        dev = r.device
        C, H, W = r.C, r.H, r.W

        def prep(g, shape, dtype):
            if g is None:
                return None
            return wp.from_torch(g.detach().to(torch.float32).reshape(shape).contiguous(),
                                 dtype=dtype)

        with _stream(ctx.like):
            g_rgb = prep(g_rgb, (C * H * W, 3), wp.vec3)
            if g_rgb is None:
                g_rgb = wp.zeros(C * H * W, dtype=wp.vec3, device=dev)
            r.backward(g_rgb, prep(g_alpha, (C * H * W,), wp.float32),
                       prep(g_depth, (C * H * W,), wp.float32))
            grads = [wp.to_torch(a).clone().to(ctx.dtype)
                     for a in (r.grad_means, r.grad_quats, r.grad_scales, r.grad_opacities,
                               r.grad_colors)]
        ctx.r = ctx.inputs = ctx.like = None
        return (*grads, *([None] * 10))


def rasterize_torch(means, quats, scales, opacities, colors, viewmats, Ks, width: int,
                    height: int, background=None, near: float = 0.01, far: float = 100.0,
                    background_depth=None, world_offsets=None, cam_world=None):
    """Differentiable render with torch tensors; see :func:`rasterize`."""
    wo = None if world_offsets is None else np.asarray(world_offsets)
    cw = None if cam_world is None else np.asarray(cam_world)
    return _RasterizeFn.apply(means, quats, scales, opacities, colors, viewmats, Ks, width,
                              height, background, background_depth, near, far, wo, cw)
