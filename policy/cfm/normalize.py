"""Per-feature affine normalisation to zero mean and unit scale, fitted on the training set."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_MIN_STD = 1e-3  # features that barely move (e.g. a fixed quaternion axis) must not explode


@dataclass
class Normalizer:
    """``(x - mean) / std`` elementwise over the trailing shape of ``mean``."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> Normalizer:
        """Stats over the first axis of ``x``."""
        x = np.asarray(x, np.float64)
        if len(x) == 0:
            raise ValueError("cannot fit a normaliser on an empty array")
        return cls(x.mean(0), np.maximum(x.std(0), _MIN_STD))

    def encode(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.std

    def decode(self, z: np.ndarray) -> np.ndarray:
        return z * self.std + self.mean

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(np.asarray(d["mean"], np.float64), np.asarray(d["std"], np.float64))
