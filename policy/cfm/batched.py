"""A trained policy over many worlds at once: one network call for every world due to replan.

Each world's noise comes from a counter-based generator keyed by (episode seed, call
number), so a world's chunks do not depend on which other worlds share its batch: N = 1
and N = 8 ask the network the same questions with the same noise.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from realissim.protocol.limits import DOF, Q_MAX, Q_MIN

from .dataset import observation
from .flow import sample
from .policy import Policy

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser on uint64 arrays (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = (x + np.uint64(0x9E3779B97F4A7C15)) & _M64
        x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _M64
        x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _M64
        return x ^ (x >> np.uint64(31))


def keyed_normal(seeds: np.ndarray, calls: np.ndarray, n: int) -> np.ndarray:
    """(k, n) standard normals, row i a pure function of (seeds[i], calls[i])."""
    seeds = np.asarray(seeds, np.int64).astype(np.uint64)
    calls = np.asarray(calls, np.int64).astype(np.uint64)
    half = (n + 1) // 2
    with np.errstate(over="ignore"):
        key = _splitmix64(_splitmix64(seeds) ^ (calls * np.uint64(0xD1B54A32D192ED03)))
        ctr = key[:, None] + np.arange(2 * half, dtype=np.uint64)[None] * np.uint64(2)
    bits = _splitmix64(ctr) >> np.uint64(11)  # 53 random bits
    u = (bits.astype(np.float64) + 0.5) / float(1 << 53)  # in (0, 1)
    u1, u2 = u[:, :half], u[:, half:]
    r = np.sqrt(-2.0 * np.log(u1))
    z = np.concatenate([r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2)], 1)
    return z[:, :n]


class BatchedPolicy:
    """A ``Policy`` (checkpoint) behind the evaluator's array interface ``act_batch``.

    Every ``period`` ticks it samples one chunk per active world from the world's joints,
    the q' in force and the pose of ``body`` (index ``body_index`` in the observation).
    """

    def __init__(self, policy: Policy, body_index: int, period: int = 30,
                 flow_steps: int | None = None, step: int | None = None):
        if period < 2:
            raise ValueError("period must be >= 2 ticks (a new trajectory holds its first tick)")
        self.policy, self.body_index, self.period = policy, int(body_index), int(period)
        self.flow_steps = flow_steps or policy.cfg.flow_steps
        self.step = step
        self.seeds = np.zeros(0, np.int64)
        self.calls = np.zeros(0, np.int64)

    def reset(self, nworld: int, seeds: Sequence[int]) -> None:
        """New episodes in all worlds: noise keys restart from each world's seed."""
        self.seeds = np.asarray(list(seeds), np.int64)
        self.calls = np.zeros(nworld, np.int64)

    def act(self, states):
        """The message interface is not offered: the evaluator uses ``act_batch``."""
        raise NotImplementedError("BatchedPolicy acts through act_batch")

    def act_batch(self, obs, pts, active: np.ndarray):
        """Chunks for every active world: (worlds, waypoints (k, m, 8), horizon)."""
        worlds = np.nonzero(active)[0]
        cfg = self.policy.cfg
        if not len(worlds):
            return worlds, np.zeros((0, cfg.chunk, cfg.action_dim)), cfg.horizon
        b = self.body_index
        pol = self.policy
        o = observation(obs.q[worlds], pts.q_des[worlds], obs.body_pos[worlds, b],
                        obs.body_quat[worlds, b])
        shape = (cfg.chunk, cfg.action_dim)
        z0 = keyed_normal(self.seeds[worlds], self.calls[worlds], shape[0] * shape[1])
        self.calls[worlds] += 1
        dev = pol.device
        ot = torch.as_tensor(pol.obs_norm.encode(o), dtype=torch.float32, device=dev)
        x0 = torch.as_tensor(z0.reshape(len(worlds), *shape), dtype=torch.float32, device=dev)
        z = sample(pol.net, ot, shape, self.flow_steps, x0=x0)
        a = pol.act_norm.decode(z.double().cpu().numpy())
        a[..., :DOF] += pts.q_des[worlds][:, None, :]
        a[..., :DOF] = np.clip(a[..., :DOF], Q_MIN, Q_MAX)
        a[..., DOF] = np.clip(a[..., DOF], 0.0, 1.0)
        return worlds, a, cfg.horizon


def load_checkpoint_policy(path: str | Path, device: str = "cpu", scene_hash: str | None = None,
                           body_names: Sequence[str] | None = None, tick_dt: float = 1 / 60,
                           replan_s: float = 0.5, flow_steps: int | None = None
                           ) -> BatchedPolicy:
    """A checkpoint as a batched policy (state representation), replanning every ``replan_s``."""
    pol = Policy.from_checkpoint(path, device=device, scene_hash=scene_hash)
    if pol.cfg.repr != "state":
        raise ValueError(f"{path}: representation {pol.cfg.repr!r}: twind eval runs state "
                         "policies here")
    names = list(body_names) if body_names is not None else [pol.cfg.body]
    if pol.cfg.body not in names:
        raise ValueError(f"{path}: the policy observes body {pol.cfg.body!r}, the scene has "
                         f"{names}")
    blob_step = torch.load(path, map_location="cpu", weights_only=True).get("step")
    period = max(2, int(round(replan_s / tick_dt)))
    return BatchedPolicy(pol, names.index(pol.cfg.body), period, flow_steps,
                         int(blob_step) if blob_step is not None else None)
