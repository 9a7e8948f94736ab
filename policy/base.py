"""What a policy is to the twin: chunks of waypoints, asked for by one call for many worlds."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from realissim.protocol.messages import State

# a policy is done once its own progress passes this (the paper's success criterion);
# the runner and the offline evaluation stop asking it there
STOP_PROGRESS = 0.9


@dataclass
class Chunk:
    """One command of a policy: m waypoints x (q' (7), progress) over ``horizon`` s."""

    waypoints: np.ndarray
    horizon: float = 1.0
    ident: str = ""


class Policy(Protocol):
    """A policy evaluated offline (``twind eval``): one call decides for every active world.

    A policy may instead offer ``act_batch(obs, points, active[, images]) -> (worlds, waypoints
    (k, m, 8), horizon)`` over arrays of all worlds (``ArrayPolicy``), which the evaluator then
    calls instead of ``act``.
    """

    period: int  # ticks between two calls

    def reset(self, nworld: int, seeds: Sequence[int]) -> None:
        """New episodes begin in all ``nworld`` worlds (``seeds`` one per world)."""

    def act(self, states: Sequence[State | None]) -> list[Chunk | None]:
        """A chunk (or None: keep the current one) per world; None states are inactive."""


class ArrayPolicy(Protocol):
    """A policy over arrays of all worlds (e.g. a network): no per-world messages are built."""

    period: int  # ticks between two calls

    def reset(self, nworld: int, seeds: Sequence[int]) -> None:
        """New episodes begin in all ``nworld`` worlds (``seeds`` one per world)."""

    def act_batch(self, obs, pts, active: np.ndarray, images: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, float]:
        """(worlds, waypoints (k, m, 8), horizon) for the active worlds of this call."""


class GroupPolicy(Protocol):
    """Several ArrayPolicies of one shape answered in one call (a checkpoint sweep).

    An ``ArrayPolicy`` class may offer ``stacked(policies) -> GroupPolicy | None``; the
    evaluator then asks all of a batch's policies at once instead of one by one.
    """

    def act_groups(self, obs, pts, asking: np.ndarray, groups: Sequence[tuple[int, slice]],
                   images: np.ndarray | None = None
                   ) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """Per (member, world slice): (worlds (absolute), waypoints (k, m, 8), horizon)."""
