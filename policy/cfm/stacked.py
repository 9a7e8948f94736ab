"""Checkpoints of one shape answered together: a sweep's policies as one vmapped network call.

A checkpoint sweep asks many policies for chunks at the same ticks, each for its own
worlds. One by one that is (policies x flow steps) small network calls, each bound by
launch latency on a GPU. Stacked, the weights of every member get a leading axis
(``torch.func.stack_module_state``) and one ``vmap`` over the members runs the whole
sampler (conditioning and every Euler step) for all of them at once. Each world keeps
its member's normalisation and its own seeded noise, so a world's chunk is the one its
member alone would have sampled (to float rounding).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

from realissim.protocol.limits import DOF

from .batched import CFMBatchPolicy
from .dataset import lowdim_observation, observation
from .flow import sample
from .images import resize
from .policy import clip_chunk


class _Sampler(nn.Module):
    """One member's whole chunk sampler as a module, so ``functional_call`` can run it."""

    def __init__(self, net: nn.Module, shape: tuple[int, int], steps: int):
        super().__init__()
        self.net, self.shape, self.steps = net, shape, steps

    def forward(self, obs: torch.Tensor, x0: torch.Tensor,
                images: torch.Tensor | None = None) -> torch.Tensor:
        cond = self.net.condition(obs, images)
        return sample(self.net, cond, self.shape, self.steps, x0=x0)


def stack_key(p: CFMBatchPolicy) -> tuple:
    """What members of one stack must share: network shape, sampling, period, device."""
    sig = p.policy.cfg.shape_signature()
    return (tuple(sorted((k, str(v)) for k, v in sig.items())), p.steps or p.policy.cfg.flow_steps,
            p.period, p.body_index, str(p.policy.device))


class CFMStack:
    """Same-shape ``CFMBatchPolicy`` members; ``act_groups`` asks several of them in one call."""

    def __init__(self, members: Sequence[CFMBatchPolicy]):
        keys = {stack_key(m) for m in members}
        if len(members) < 1 or len(keys) != 1:
            raise ValueError("stacked policies must share shape, flow steps, period and device")
        self.members = list(members)
        first = members[0].policy
        self.cfg, self.device = first.cfg, first.device
        steps = members[0].steps or self.cfg.flow_steps
        shape = (self.cfg.chunk, self.cfg.action_dim)
        samplers = [_Sampler(m.policy.net, shape, steps) for m in members]
        self.params, self.buffers = stack_module_state(samplers)
        # the template only lends its structure: functional_call swaps in each member's weights
        self.template = copy.deepcopy(samplers[0]).to("meta")
        self.obs_mean, self.obs_std = self._stats("obs_norm", (self.cfg.lowdim,))
        self.act_mean, self.act_std = self._stats("act_norm", shape)

    def _stats(self, which: str, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Every member's normaliser, broadcast to ``shape`` (per feature or per waypoint)."""
        norms = [getattr(m.policy, which) for m in self.members]
        return (np.stack([np.broadcast_to(n.mean, shape) for n in norms]),
                np.stack([np.broadcast_to(n.std, shape) for n in norms]))

    @classmethod
    def of(cls, policies: Sequence) -> CFMStack | None:
        """A stack of ``policies`` when there are several and all can share one; else None."""
        if len(policies) < 2 or not all(isinstance(p, CFMBatchPolicy) for p in policies):
            return None
        if len({stack_key(p) for p in policies}) != 1:
            return None
        return cls(policies)

    def _run(self, members: np.ndarray, obs: torch.Tensor, x0: torch.Tensor,
             images: torch.Tensor | None) -> torch.Tensor:
        idx = torch.as_tensor(members, device=self.device)
        params = {k: v[idx] for k, v in self.params.items()}
        buffers = {k: v[idx] for k, v in self.buffers.items()}

        def one(p, b, o, x, im=None):
            return functional_call(self.template, (p, b), (o, x, im))

        with torch.no_grad():
            if images is None:
                return vmap(one)(params, buffers, obs, x0)
            return vmap(one)(params, buffers, obs, x0, images)

    def act_groups(self, obs, pts, asking: np.ndarray, groups: Sequence[tuple[int, slice]],
                   images: np.ndarray | None = None
                   ) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """Per group (member index, world slice): (worlds, waypoints (k, m, 8), horizon) for
        its asking worlds, as ``members[p].act_batch`` on that slice would return them;
        ``images`` (N, H, W, 3): the camera's view of every world (image members)."""
        cfg = self.cfg
        worlds = [np.nonzero(asking[sl])[0] + sl.start for _, sl in groups]
        res = [(w, np.zeros((0, cfg.chunk, cfg.action_dim)), cfg.horizon) for w in worlds]
        live = [g for g, w in enumerate(worlds) if len(w)]
        if not live:
            return res
        # ragged groups are padded to the longest with copies of their first world (the
        # copies get zero noise and are dropped)
        width = max(len(worlds[g]) for g in live)
        rows = np.stack([np.pad(worlds[g], (0, width - len(worlds[g])), mode="edge")
                         for g in live])
        member = np.array([groups[g][0] for g in live])
        noise = np.zeros((len(live), width, cfg.chunk, cfg.action_dim))
        for i, g in enumerate(live):
            p, sl = groups[g]
            noise[i, :len(worlds[g])] = self.members[p].noise(worlds[g] - sl.start)
        q, q_des = obs.q[rows], pts.q_des[rows]
        img = None
        if cfg.images:
            if images is None:
                raise ValueError(f"a {cfg.repr!r} policy needs {cfg.camera!r} images")
            img = torch.as_tensor(resize(np.asarray(images)[rows], cfg.image_size),
                                  device=self.device)
            o = lowdim_observation(q, q_des)
        else:
            b = self.members[0].body_index
            o = observation(q, q_des, obs.body_pos[rows, b], obs.body_quat[rows, b],
                            cfg.rotation)
        o = (o - self.obs_mean[member, None]) / self.obs_std[member, None]
        z = self._run(member, torch.as_tensor(o, dtype=torch.float32, device=self.device),
                      torch.as_tensor(noise, dtype=torch.float32, device=self.device), img)
        a = z.double().cpu().numpy() * self.act_std[member, None] + self.act_mean[member, None]
        a[..., :DOF] += q_des[:, :, None, :]
        clip_chunk(a)
        for i, g in enumerate(live):
            res[g] = (worlds[g], a[i, :len(worlds[g])], cfg.horizon)
        return res
