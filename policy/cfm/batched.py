"""A trained checkpoint as a policy of many worlds (``twind eval --checkpoint``).

The same receding horizon as ``realissim-policy``: every ``period`` ticks each active
world gets a fresh chunk sampled from its newest state, all worlds in one batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from realissim.protocol.limits import DOF, Q_MAX, Q_MIN
from realissim.protocol.messages import State

from ..base import Chunk
from .policy import Policy

TICK_DT = 1.0 / 60.0


class CheckpointPolicy:
    """``Policy`` (one network) behind the batched evaluator's interface."""

    def __init__(self, policy: Policy, period_s: float = 0.5, steps: int | None = None,
                 step: int | None = None):
        if not 0 < period_s < policy.cfg.horizon:
            raise ValueError(f"period {period_s} s must lie in (0, horizon "
                             f"{policy.cfg.horizon} s)")
        self.policy = policy
        self.period = max(2, int(round(period_s / TICK_DT)))
        self.steps = steps
        self.step = step  # the training step of the checkpoint (sweep plots)
        self._rng = np.random.default_rng(0)
        self._calls = 0

    def reset(self, nworld: int, seeds: Sequence[int]) -> None:
        """New episodes: the sampling noise is seeded from the episodes' seeds."""
        self._rng = np.random.default_rng([int(s) for s in seeds] or [0])
        self._calls = 0

    def act(self, states: Sequence[State | None]) -> list[Chunk | None]:
        """One chunk per active world, sampled in one batch."""
        live = [i for i, s in enumerate(states) if s is not None]
        out: list[Chunk | None] = [None] * len(states)
        if not live:
            return out
        body = self.policy.cfg.body
        ss = [states[i] for i in live]
        b = ss[0].bodies.names.index(body)
        w = self.policy.sample(np.stack([s.q for s in ss]), np.stack([s.q_des for s in ss]),
                               np.stack([s.bodies.pos[b] for s in ss]),
                               np.stack([s.bodies.quat[b] for s in ss]),
                               seed=int(self._rng.integers(2**31)), steps=self.steps)
        w[..., :DOF] = np.clip(w[..., :DOF], Q_MIN, Q_MAX)
        w[..., DOF] = np.clip(w[..., DOF], 0.0, 1.0)
        self._calls += 1
        h = self.policy.cfg.horizon
        for k, i in enumerate(live):
            out[i] = Chunk(w[k], h, f"cfm-{self._calls}-{i}")
        return out


def load_checkpoint_policy(path: str | Path, device: str = "cpu", scene_hash: str | None = None,
                           period_s: float = 0.5, ema: bool = True) -> CheckpointPolicy:
    """A checkpoint ready for ``twind eval`` (refuses another scene's)."""
    from .checkpoint import load_checkpoint

    pol = Policy.from_checkpoint(path, device, ema=ema, scene_hash=scene_hash)
    step = int(load_checkpoint(path)["step"])
    return CheckpointPolicy(pol, period_s, step=step)
