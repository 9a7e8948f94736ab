"""The policy's configuration: chunk shape, representation, network size and training knobs."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from realissim.protocol.limits import DOF

REPRESENTATIONS = ("state",)  # image representations (static, wrist, real) are not built yet
# fields that fix the checkpoint's tensor shapes or meaning: a resume or load must match them
SHAPE_FIELDS = ("repr", "chunk", "horizon", "obs_dim", "channels", "cond_dim", "body")


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that defines a policy; saved in every checkpoint."""

    repr: str = "state"
    body: str = "tblock"  # the object the state representation observes
    chunk: int = 32  # waypoints per chunk (m)
    horizon: float = 1.0  # seconds the chunk spans (H)
    channels: tuple[int, ...] = (64, 128)  # U-Net widths, one per level
    cond_dim: int = 128  # width of the observation + time embedding
    lr: float = 1e-3
    weight_decay: float = 1e-6
    batch: int = 128
    ema_decay: float = 0.995
    flow_steps: int = 10  # Euler steps at inference
    seed: int = 0

    def __post_init__(self) -> None:
        if self.repr not in REPRESENTATIONS:
            raise ValueError(f"repr {self.repr!r} is not one of {REPRESENTATIONS}")
        if self.chunk < 4 or self.chunk % (2 ** (len(self.channels) - 1)):
            raise ValueError(f"chunk {self.chunk} must be >= 4 and divisible by "
                             f"{2 ** (len(self.channels) - 1)} (one halving per U-Net level)")
        if not 0 < self.horizon <= 60:
            raise ValueError(f"horizon {self.horizon} s must lie in (0, 60]")
        if not self.channels or min(self.channels) < 8 or any(c % 8 for c in self.channels):
            raise ValueError(f"channels {self.channels} must be multiples of 8 (GroupNorm)")
        if self.flow_steps < 1 or self.batch < 1 or not 0 <= self.ema_decay < 1:
            raise ValueError("flow_steps and batch must be >= 1, ema_decay in [0, 1)")

    @property
    def action_dim(self) -> int:
        """Per waypoint: 7 joint targets and progress."""
        return DOF + 1

    @property
    def obs_dim(self) -> int:
        """Current joints, the q' in force, object position and quaternion."""
        return 2 * DOF + 3 + 4

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (saved with the checkpoint)."""
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        """Inverse of ``to_dict``; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        extra = set(d) - names
        if extra:
            raise ValueError(f"unknown policy config keys {sorted(extra)}")
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(int(c) for c in d["channels"])
        return cls(**d)

    def shape_signature(self) -> dict[str, Any]:
        """The fields a checkpoint must share with whoever loads it."""
        d = self.to_dict()
        return {k: (d[k] if k in d else getattr(self, k)) for k in SHAPE_FIELDS}
