"""A small 1-D temporal U-Net that predicts the flow's velocity over an action chunk.

As in Diffusion Policy's ConditionalUnet1D: residual conv blocks over the chunk's time
axis, FiLM-conditioned on the observation and the flow time, one halving per level.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of flow times t in [0, 1], shape (B,) -> (B, dim)."""
    half = dim // 2
    freq = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device) / max(half - 1, 1))
    a = 100.0 * t[:, None] * freq[None]  # t in [0, 1]: stretch it over the frequencies
    return torch.cat([a.sin(), a.cos()], -1)


class ConvBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 5):
        super().__init__(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(8, cout), nn.Mish())


class ResBlock(nn.Module):
    """Two conv blocks; the conditioning scales and shifts the first one's output (FiLM)."""

    def __init__(self, cin: int, cout: int, cond_dim: int):
        super().__init__()
        self.a, self.b = ConvBlock(cin, cout), ConvBlock(cout, cout)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        h = self.a(x)
        scale, shift = self.film(c)[..., None].chunk(2, 1)
        h = self.b(h * (1 + scale) + shift)
        return h + self.skip(x)


class TemporalUNet(nn.Module):
    """velocity(x_t (B, m, A), t (B,), obs (B, O)) -> (B, m, A)."""

    def __init__(self, action_dim: int, obs_dim: int, channels: tuple[int, ...] = (64, 128),
                 cond_dim: int = 128):
        super().__init__()
        self.cond_dim = cond_dim
        self.cond = nn.Sequential(nn.Linear(obs_dim + cond_dim, cond_dim), nn.Mish(),
                                  nn.Linear(cond_dim, cond_dim))
        widths = [action_dim, *channels]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:])):
            last = i == len(channels) - 1
            self.down.append(nn.ModuleList([
                ResBlock(cin, cout, cond_dim), ResBlock(cout, cout, cond_dim),
                nn.Identity() if last else nn.Conv1d(cout, cout, 3, 2, 1)]))
        mid = channels[-1]
        self.mid = nn.ModuleList([ResBlock(mid, mid, cond_dim), ResBlock(mid, mid, cond_dim)])
        # up level i (deepest first) joins skip i and widens back to channels[i-1]
        self.up = nn.ModuleList()
        for i in range(len(channels) - 1, 0, -1):
            cin, cout = channels[i], channels[i - 1]
            self.up.append(nn.ModuleList([
                ResBlock(2 * cin, cout, cond_dim), ResBlock(cout, cout, cond_dim),
                nn.ConvTranspose1d(cout, cout, 4, 2, 1)]))
        self.top = ResBlock(2 * channels[0], channels[0], cond_dim)
        self.head = nn.Sequential(ConvBlock(channels[0], channels[0]),
                                  nn.Conv1d(channels[0], action_dim, 1))

    def condition(self, obs: torch.Tensor, images: torch.Tensor | None = None) -> torch.Tensor:
        """What ``forward`` is conditioned on: the (normalised) observation as it is."""
        return obs

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        c = self.cond(torch.cat([obs, time_embedding(t, self.cond_dim)], -1))
        h = x.transpose(1, 2)  # convolve over the chunk's time axis
        skips = []
        for r1, r2, down in self.down:
            h = r2(r1(h, c), c)
            skips.append(h)
            h = down(h)
        for r in self.mid:
            h = r(h, c)
        for r1, r2, up in self.up:
            h = up(r2(r1(torch.cat([h, skips.pop()], 1), c), c))
        h = self.top(torch.cat([h, skips.pop()], 1), c)
        return self.head(h).transpose(1, 2)
