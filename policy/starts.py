"""Seeded random start poses of the block, as the expert's demonstrations are drawn."""

from __future__ import annotations

import math

import numpy as np

from .expert import ExpertConfig
from .pushing import pose_cost

# where random starts are drawn (the range of the shipped evaluation starts)
START_X, START_Y = (0.42, 0.68), (-0.22, 0.22)


def random_starts(n: int, seed: int, goal: np.ndarray, x: tuple = START_X, y: tuple = START_Y,
                  min_cost: float = 0.04, rho: float = ExpertConfig.rho) -> np.ndarray:
    """(n, 3) block poses (x, y, yaw rad) drawn from ``seed``, none trivially near ``goal``."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, 3))
    for i in range(n):
        for _ in range(1000):
            p = np.array([rng.uniform(*x), rng.uniform(*y), rng.uniform(-math.pi, math.pi)])
            if float(pose_cost(p, goal, rho)) > min_cost:
                out[i] = p
                break
        else:
            raise RuntimeError("no start pose far enough from the goal")
    return out
