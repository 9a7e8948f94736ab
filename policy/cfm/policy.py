"""A trained policy: observation in, action chunk (q', progress) out, in the robot's units."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from realissim.protocol.limits import DOF, Q_MAX, Q_MIN

from .checkpoint import load_checkpoint
from .config import PolicyConfig
from .dataset import observation
from .flow import sample
from .net import TemporalUNet
from .normalize import Normalizer


def make_net(cfg: PolicyConfig) -> TemporalUNet:
    """The denoiser the config describes."""
    return TemporalUNet(cfg.action_dim, cfg.obs_dim, cfg.channels, cfg.cond_dim)


class Policy:
    """Samples chunks from a network and the normalisation it was trained with."""

    def __init__(self, cfg: PolicyConfig, net: torch.nn.Module, obs_norm: Normalizer,
                 act_norm: Normalizer, device: str = "cpu", scene_hash: str = ""):
        self.cfg = cfg
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.obs_norm, self.act_norm = obs_norm, act_norm
        self.scene_hash = scene_hash

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", ema: bool = True,
                        repr: str | None = None, scene_hash: str | None = None) -> Policy:
        """Load the EMA (or raw) weights; refuses a checkpoint of another repr or scene."""
        blob = load_checkpoint(path, repr=repr, scene_hash=scene_hash)
        cfg = blob["config"]
        net = make_net(cfg)
        net.load_state_dict(blob["ema"]["model"] if ema else blob["model"])
        norm = blob["normalizer"]
        return cls(cfg, net, Normalizer.from_dict(norm["obs"]), Normalizer.from_dict(norm["act"]),
                   device, blob["scene_hash"])

    def sample(self, q: np.ndarray, q_des: np.ndarray, pos: np.ndarray, quat: np.ndarray,
               seed: int | None = None, steps: int | None = None) -> np.ndarray:
        """Chunks (…, m, 8) of absolute q' and progress for observations (…, 7/7/3/4), unclipped.

        ``q`` are the measured joints, ``q_des`` the q' in force (the chunk continues it),
        ``pos``/``quat`` the object's origin pose.
        """
        obs = observation(q, q_des, pos, quat)
        lead = obs.shape[:-1]
        o = torch.as_tensor(self.obs_norm.encode(obs.reshape(-1, obs.shape[-1])),
                            dtype=torch.float32, device=self.device)
        g = None
        if seed is not None:
            g = torch.Generator(device=self.device)
            g.manual_seed(int(seed))
        z = sample(self.net, o, (self.cfg.chunk, self.cfg.action_dim),
                   steps or self.cfg.flow_steps, g)
        a = self.act_norm.decode(z.double().cpu().numpy())
        a[..., :DOF] += np.asarray(q_des, np.float64).reshape(-1, 1, DOF)
        return a.reshape(*lead, self.cfg.chunk, self.cfg.action_dim)

    def act(self, q: np.ndarray, q_des: np.ndarray, pos: np.ndarray, quat: np.ndarray,
            seed: int | None = None, steps: int | None = None) -> np.ndarray:
        """One chunk (m, 8) ready to send: q' within the Franka limits, progress in [0, 1]."""
        w = self.sample(q, q_des, pos, quat, seed, steps)
        w[..., :DOF] = np.clip(w[..., :DOF], Q_MIN, Q_MAX)
        w[..., DOF] = np.clip(w[..., DOF], 0.0, 1.0)
        return w
