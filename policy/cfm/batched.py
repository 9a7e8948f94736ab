"""A checkpoint as a batched policy of the offline evaluator (``twind eval``).

One call decides for every active world: the observations of all worlds go through
the network as one batch. Each world draws its flow noise from its own generator,
seeded by its episode, so an episode's outcome does not depend on which worlds share
its batch. Image policies name the camera they need (``camera``, ``image_size``); the
evaluator renders it for every world and passes the images in.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..base import GroupPolicy
from .policy import Policy, calm_progress, clip_chunk


class CFMBatchPolicy:
    """An ``ArrayPolicy`` (the evaluator calls ``act_batch``) over a trained CFM policy."""

    def __init__(self, policy: Policy, period_s: float = 0.5, tick_dt: float = 1.0 / 60.0,
                 steps: int | None = None, step: int | None = None, body_index: int = 0):
        if not 0 < period_s < policy.cfg.horizon:
            raise ValueError(f"period {period_s} s must lie in (0, horizon "
                             f"{policy.cfg.horizon} s), or the robot waits between chunks")
        self.policy, self.steps, self.step = policy, steps, step
        self.body_index = int(body_index)  # of the observed object among the worlds' bodies
        self.period = max(1, int(round(period_s / tick_dt)))
        self.camera = policy.cfg.camera if policy.cfg.images else None
        self.image_size = policy.cfg.image_size if policy.cfg.images else None
        self._rngs: list[np.random.Generator] = []

    def reset(self, nworld: int, seeds: Sequence[int]) -> None:
        """One noise generator per world, seeded by its episode."""
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]

    @staticmethod
    def stacked(policies: Sequence) -> GroupPolicy | None:
        """Several same-shape checkpoints as one vmapped call (``CFMStack``), else None."""
        from .stacked import CFMStack

        return CFMStack.of(policies)

    def noise(self, worlds: np.ndarray) -> np.ndarray:
        """The flow's start (k, m, 8) of these worlds' next chunks, from their generators."""
        shape = (self.policy.cfg.chunk, self.policy.cfg.action_dim)
        x = np.stack([self._rngs[w].standard_normal(shape) for w in worlds])
        # as Policy.sample does: the stacked sweep takes this noise and never calls it
        return x if self.policy.progress_noise else calm_progress(x)

    def act_batch(self, obs, pts, active: np.ndarray, images: np.ndarray | None = None):
        """(worlds, waypoints (k, m, 8), horizon) for the active worlds; ``images`` (N, H, W, 3)
        of the policy's camera in every world (image policies)."""
        worlds = np.nonzero(active)[0]
        cfg = self.policy.cfg
        if not len(worlds):
            return worlds, np.zeros((0, cfg.chunk, cfg.action_dim)), cfg.horizon
        noise = self.noise(worlds)
        img = pos = quat = None
        if cfg.images:
            if images is None:
                raise ValueError(f"a {cfg.repr!r} policy needs {cfg.camera!r} images")
            img = np.asarray(images)[worlds]
        else:
            b = self.body_index
            pos, quat = obs.body_pos[worlds, b], obs.body_quat[worlds, b]
        w = self.policy.sample(obs.q[worlds], pts.q_des[worlds], pos, quat, steps=self.steps,
                               image=img, noise=noise)
        return worlds, clip_chunk(w), cfg.horizon


def load_checkpoint_policy(path: str | Path, device: str = "cpu", scene_hash: str | None = None,
                           body_names: Sequence[str] | None = None, period_s: float = 0.5,
                           tick_dt: float = 1.0 / 60.0, steps: int | None = None,
                           ema: bool = True, cuda_graphs: bool = True,
                           progress_noise: bool = False) -> CFMBatchPolicy:
    """A checkpoint as a batched policy; refuses one of another scene or of an unknown body.
    ``cuda_graphs``: on a CUDA device, replay the flow as a captured graph;
    ``progress_noise``: see ``calm_progress``."""
    pol = Policy.from_checkpoint(path, device, ema=ema, scene_hash=scene_hash,
                                 cuda_graphs=cuda_graphs, progress_noise=progress_noise)
    body = 0
    if not pol.cfg.images:
        names = list(body_names) if body_names is not None else [pol.cfg.body]
        if pol.cfg.body not in names:
            raise ValueError(f"{path}: observes body {pol.cfg.body!r}, the scene has {names}")
        body = names.index(pol.cfg.body)
    return CFMBatchPolicy(pol, period_s, tick_dt, steps, pol.step, body)
