"""The flow's Euler loop as one CUDA graph per (batch bucket, steps): replayed, not relaunched.

A chunk of the default net is ~100 small kernels per Euler step, so on the GPU sampling is
launch-bound (about 5 ms a step at batch 1, bench/RESULTS.md): ten steps cost more in Python
and launches than in arithmetic. Captured once, the whole loop replays as one graph launch.

Batches are padded up to the next power of two so that a handful of graphs serves every
batch size the evaluator sees as its worlds finish; the rows are independent (the net
normalises per sample), so padding changes no real row's numbers beyond the kernels'
own choice of algorithm for the larger batch. The graphs share one memory pool.
"""

from __future__ import annotations

import threading

import torch
from torch import nn


def bucket(n: int) -> int:
    """The padded batch a graph is captured for: the next power of two >= n."""
    return 1 << max(0, int(n) - 1).bit_length()


class _Graph:
    """One captured loop: static inputs, the replayable graph, its output."""

    def __init__(self, net: nn.Module, rows: int, shape: tuple[int, int], cond_dim: int,
                 steps: int, device: torch.device, dtype: torch.dtype, pool):
        self.x0 = torch.zeros((rows, *shape), device=device, dtype=dtype)
        self.cond = torch.zeros((rows, cond_dim), device=device, dtype=dtype)
        dt = 1.0 / steps
        # held by the graph's owner: the graph reads these addresses on every replay, and
        # memory freed after capture would be reused by other tensors
        self.ts = [torch.full((rows,), k * dt, device=device, dtype=dtype) for k in range(steps)]

        def loop() -> torch.Tensor:
            x = self.x0
            for t in self.ts:
                x = x + dt * net(x, t, self.cond)
            return x

        # warm up on a side stream (cuDNN picks its algorithms, lazy state is built) before
        # capture, as torch.cuda.graphs asks
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side), torch.no_grad():
            for _ in range(2):
                loop()
        torch.cuda.current_stream(device).wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.no_grad(), torch.cuda.graph(self.graph, pool=pool,
                                               capture_error_mode="thread_local"):
            self.out = loop()


class GraphedSampler:
    """``flow.sample`` for CUDA nets, replaying a captured Euler loop per batch bucket."""

    def __init__(self, net: nn.Module):
        self.net = net
        self._graphs: dict[tuple, _Graph] = {}
        self._pool = None
        self._lock = threading.Lock()  # the runner samples from its worker thread

    @property
    def captured(self) -> list[tuple]:
        """The (rows, steps, shape, cond_dim, dtype) keys captured so far."""
        return list(self._graphs)

    def __call__(self, cond: torch.Tensor, x0: torch.Tensor, steps: int) -> torch.Tensor:
        """Chunks (B, m, A) from noise ``x0`` (B, m, A) and conditioning ``cond`` (B, C)."""
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        if cond.device.type != "cuda":
            raise ValueError(f"CUDA graphs need a CUDA tensor, got {cond.device}")
        n = cond.shape[0]
        rows = bucket(n)
        key = (rows, int(steps), tuple(x0.shape[1:]), cond.shape[1], cond.dtype)
        with self._lock:
            g = self._graphs.get(key)
            if g is None:
                if self._pool is None:
                    self._pool = torch.cuda.graph_pool_handle()
                g = _Graph(self.net, rows, key[2], key[3], key[1], cond.device, cond.dtype,
                           self._pool)
                self._graphs[key] = g
            g.cond[:n].copy_(cond)
            g.x0[:n].copy_(x0)
            if n < rows:  # padding rows: zeros, so they stay finite and cheap to reason about
                g.cond[n:].zero_()
                g.x0[n:].zero_()
            g.graph.replay()
            return g.out[:n].clone()
