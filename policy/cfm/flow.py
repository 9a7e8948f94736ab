"""Conditional flow matching on the straight (rectified-flow / OT) path, and its Euler sampler.

x_t = (1 - t) x_0 + t x_1 with x_0 ~ N(0, I) and x_1 a normalised action chunk; the net
learns the velocity x_1 - x_0. Sampling integrates dx/dt = v(x, t) from t = 0 to 1.
"""

from __future__ import annotations

import torch
from torch import nn


def cfm_loss(net: nn.Module, x1: torch.Tensor, obs: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
    """Mean squared error of the predicted velocity at random times on the straight path."""
    x0 = torch.randn(x1.shape, generator=generator, device=x1.device, dtype=x1.dtype)
    t = torch.rand(x1.shape[0], generator=generator, device=x1.device, dtype=x1.dtype)
    xt = (1 - t)[:, None, None] * x0 + t[:, None, None] * x1
    return torch.mean((net(xt, t, obs) - (x1 - x0)) ** 2)


@torch.no_grad()
def sample(net: nn.Module, obs: torch.Tensor, shape: tuple[int, int], steps: int,
           generator: torch.Generator | None = None, x0: torch.Tensor | None = None
           ) -> torch.Tensor:
    """Chunks (B, *shape) for observations (B, O) after ``steps`` Euler steps from noise
    (``x0``, or drawn from ``generator``)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    x = x0.to(obs.device, obs.dtype) if x0 is not None else torch.randn(
        (obs.shape[0], *shape), generator=generator, device=obs.device, dtype=obs.dtype)
    dt = 1.0 / steps
    for k in range(steps):
        t = torch.full((obs.shape[0],), k * dt, device=obs.device, dtype=obs.dtype)
        x = x + dt * net(x, t, obs)
    return x
