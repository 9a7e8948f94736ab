"""Exponential moving average of a network's weights, with a warm-up so early steps count."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Holds ``model``'s averaged copy; ``update`` after every optimiser step."""

    def __init__(self, model: nn.Module, decay: float):
        self.decay = float(decay)
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        # (1 + n) / (10 + n): the average is not dragged towards the random init
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        # one multi-tensor launch on a GPU (a launch per weight made it a share of each step)
        torch._foreach_lerp_(list(self.model.parameters()),
                             [p.detach() for p in model.parameters()], 1 - d)
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "updates": self.updates}

    def load_state_dict(self, d: dict) -> None:
        self.model.load_state_dict(d["model"])
        self.updates = int(d["updates"])
