"""One optimiser step of CFM training: eager, or replayed as one CUDA graph.

The denoiser is a few hundred small kernels forward and backward, so on a GPU the eager step
is launch-bound: the H100 trained the default net at 26-41 steps/s (bench/RESULTS.md), far
below what its arithmetic costs. For the state representation the whole step (batch draw,
forward, backward, AdamW) has static shapes and no host reads, so it is captured once and
replayed. Image representations keep the eager step: their random shift reads offsets on
the host.
"""

from __future__ import annotations

import torch
from torch import nn

from .flow import cfm_loss
from .vision import random_shift


def draw_rows(n: int, batch: int, cdf: torch.Tensor | None, device: torch.device,
              generator: torch.Generator | None = None) -> torch.Tensor:
    """A batch's row indices on ``device``: uniform over ``n`` rows, or by the weights whose
    cumulative sum is ``cdf`` (inverse-CDF sampling: no host read, so it can be captured)."""
    if cdf is None:
        return torch.randint(n, (batch,), device=device, generator=generator)
    u = torch.rand(batch, device=device, dtype=cdf.dtype, generator=generator)
    return torch.searchsorted(cdf, u * cdf[-1]).clamp_(max=n - 1)


class EagerStep:
    """The step as plain torch calls; batch rows and noise from the CPU generator on the CPU
    (bit for bit what the checkpoints' resume tests pin), rows from it on any device."""

    def __init__(self, net: nn.Module, opt: torch.optim.Optimizer, obs: torch.Tensor,
                 act: torch.Tensor, batch_rows, gen: torch.Generator,
                 images: torch.Tensor | None = None, image_index: torch.Tensor | None = None,
                 aug_shift: int = 0):
        self.net, self.opt, self.obs, self.act = net, opt, obs, act
        self.batch_rows, self.gen = batch_rows, gen
        self.images, self.image_index, self.aug_shift = images, image_index, aug_shift

    def __call__(self) -> torch.Tensor:
        """One step; returns its loss (a 0-d tensor on the device, not read back)."""
        dev = self.obs.device
        idx = self.batch_rows().to(dev)
        img = None
        if self.images is not None:
            img = random_shift(self.images[self.image_index[idx]], self.aug_shift, self.gen)
        cond = self.net.condition(self.obs[idx], img)
        loss = cfm_loss(self.net, self.act[idx], cond,
                        generator=self.gen if dev.type == "cpu" else None)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return loss.detach()


class GraphedStep:
    """The step captured as one CUDA graph (rows and noise from the device's default
    generator, which graph replays advance); the optimiser must be ``capturable``."""

    WARMUP = 3  # eager steps on a side stream before capture, as torch.cuda.graphs asks

    def __init__(self, net: nn.Module, opt: torch.optim.Optimizer, obs: torch.Tensor,
                 act: torch.Tensor, batch: int, weights: torch.Tensor | None = None):
        if obs.device.type != "cuda":
            raise ValueError(f"a graphed step needs a CUDA device, not {obs.device}")
        self.net, self.opt, self.obs, self.act = net, opt, obs, act
        self.batch = min(batch, obs.shape[0])
        self.cdf = None if weights is None else torch.cumsum(
            weights.to(obs.device, torch.float64), 0)
        self.graph: torch.cuda.CUDAGraph | None = None
        self.loss: torch.Tensor | None = None
        self._warm = 0
        self._side = torch.cuda.Stream(obs.device)

    def _step(self) -> torch.Tensor:
        idx = draw_rows(self.obs.shape[0], self.batch, self.cdf, self.obs.device)
        loss = cfm_loss(self.net, self.act[idx], self.net.condition(self.obs[idx], None))
        loss.backward()
        self.opt.step()
        return loss.detach()

    def __call__(self) -> torch.Tensor:
        """One step (the first few eager, then the replayed graph); returns its loss."""
        if self.graph is not None:
            self.graph.replay()
            return self.loss.clone()
        cur = torch.cuda.current_stream(self.obs.device)
        self._side.wait_stream(cur)
        with torch.cuda.stream(self._side):
            self.opt.zero_grad(set_to_none=True)
            loss = self._step()
        cur.wait_stream(self._side)
        self._warm += 1
        if self._warm == self.WARMUP:
            # grads set to None so that the graph's backward allocates them from its pool and
            # every replay writes (not accumulates) them
            self.opt.zero_grad(set_to_none=True)
            self.graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self.graph):
                self.loss = self._step()
        return loss
