"""A trained policy: observation in, action chunk (q', progress) out, in the robot's units."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from realissim.protocol.limits import DOF, Q_MAX, Q_MIN

from .checkpoint import load_checkpoint
from .config import PolicyConfig
from .dataset import lowdim_observation, observation
from .flow import sample
from .graphed import GraphedSampler
from .images import resize
from .net import TemporalUNet
from .normalize import Normalizer
from .vision import ImageConditionedNet


def clip_chunk(w: np.ndarray) -> np.ndarray:
    """Chunks (..., m, 8) made sendable in place: q' within the Franka limits, progress in
    [0, 1]; returns ``w``."""
    w[..., :DOF] = np.clip(w[..., :DOF], Q_MIN, Q_MAX)
    w[..., DOF] = np.clip(w[..., DOF], 0.0, 1.0)
    return w


def calm_progress(x0: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """The flow's start (…, m, 8) with the progress channel at 0, in place; returns ``x0``.

    Drawn like the joints, progress varies by ~0.1 (sd) between samples for one state, so a
    stop on "progress > 0.9" fires on a lucky draw centimetres short of the goal; from 0 it
    follows the flow's central path (sd ~0.02, about what the median of 16 draws gives).
    """
    x0[..., DOF] = 0
    return x0


def make_net(cfg: PolicyConfig) -> torch.nn.Module:
    """The network the config describes: the denoiser, behind an image encoder for images."""
    unet = TemporalUNet(cfg.action_dim, cfg.obs_dim, cfg.channels, cfg.cond_dim)
    if cfg.images:
        return ImageConditionedNet(unet, cfg.vision_dim, cfg.vision_width)
    return unet


class Policy:
    """Samples chunks from a network and the normalisation it was trained with."""

    def __init__(self, cfg: PolicyConfig, net: torch.nn.Module, obs_norm: Normalizer,
                 act_norm: Normalizer, device: str = "cpu", scene_hash: str = "",
                 step: int | None = None, cuda_graphs: bool = True,
                 progress_noise: bool = False):
        self.cfg = cfg
        # True: progress starts from noise as in training (see calm_progress)
        self.progress_noise = progress_noise
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        # on the GPU the Euler loop is launch-bound: replay it as a captured graph
        self._graphed = (GraphedSampler(self.net)
                         if cuda_graphs and self.device.type == "cuda" else None)
        self.obs_norm, self.act_norm = obs_norm, act_norm
        self.scene_hash = scene_hash
        self.step = step  # the training step of the checkpoint (None: not from one)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", ema: bool = True,
                        repr: str | None = None, scene_hash: str | None = None,
                        camera: str | None = None,
                        image_size: tuple[int, int] | None = None,
                        cuda_graphs: bool = True, progress_noise: bool = False) -> Policy:
        """Load the EMA (or raw) weights; refuses a checkpoint of another repr, scene, camera
        or image size (those given). ``cuda_graphs``: replay the flow as a CUDA graph there;
        ``progress_noise``: draw progress's flow start too (see ``calm_progress``)."""
        blob = load_checkpoint(path, repr=repr, scene_hash=scene_hash, camera=camera,
                               image_size=image_size)
        cfg = blob["config"]
        net = make_net(cfg)
        net.load_state_dict(blob["ema"]["model"] if ema else blob["model"])
        norm = blob["normalizer"]
        return cls(cfg, net, Normalizer.from_dict(norm["obs"]), Normalizer.from_dict(norm["act"]),
                   device, blob["scene_hash"], int(blob["step"]), cuda_graphs, progress_noise)

    def sample(self, q: np.ndarray, q_des: np.ndarray, pos: np.ndarray | None = None,
               quat: np.ndarray | None = None, seed: int | None = None,
               steps: int | None = None, image: np.ndarray | None = None,
               noise: np.ndarray | None = None) -> np.ndarray:
        """Chunks (…, m, 8) of absolute q' and progress for observations (…, 7/7/3/4), unclipped.

        ``q`` are the measured joints, ``q_des`` the q' in force (the chunk continues it),
        ``pos``/``quat`` the object's origin pose (state), ``image`` the camera's
        (…, H, W, 3) uint8 view (image representations; resized to the policy's size);
        ``noise`` (…, m, 8) the flow's start instead of draws seeded by ``seed`` (its progress
        channel is zeroed unless ``progress_noise``).
        """
        if self.cfg.images:
            if image is None:
                raise ValueError(f"a {self.cfg.repr!r} policy needs the {self.cfg.camera!r} image")
            obs = lowdim_observation(q, q_des)
        else:
            if pos is None or quat is None:
                raise ValueError("a 'state' policy needs the object's pos and quat")
            obs = observation(q, q_des, pos, quat, self.cfg.rotation)
        lead = obs.shape[:-1]
        o = torch.as_tensor(self.obs_norm.encode(obs.reshape(-1, obs.shape[-1])),
                            dtype=torch.float32, device=self.device)
        img = None
        if self.cfg.images:
            h, w = self.cfg.image_size
            img = resize(np.asarray(image), (h, w)).reshape(-1, h, w, 3)
            if len(img) != len(o):
                raise ValueError(f"{len(img)} images for {len(o)} observations")
            img = torch.as_tensor(img, device=self.device)
        g = None
        if seed is not None:
            g = torch.Generator(device=self.device)
            g.manual_seed(int(seed))
        with torch.no_grad():
            cond = self.net.condition(o, img)
        shape = (self.cfg.chunk, self.cfg.action_dim)
        steps = steps or self.cfg.flow_steps
        if noise is not None:
            x0 = torch.as_tensor(np.asarray(noise, np.float32).reshape(-1, *shape)).to(
                self.device)
        else:
            x0 = torch.randn((len(cond), *shape), generator=g, device=self.device,
                             dtype=cond.dtype)
        if not self.progress_noise:
            x0 = calm_progress(x0.clone() if noise is not None else x0)
        if self._graphed is not None:
            z = self._graphed(cond, x0, steps)
        else:
            z = sample(self.net, cond, shape, steps, x0=x0)
        a = self.act_norm.decode(z.double().cpu().numpy())
        a[..., :DOF] += np.asarray(q_des, np.float64).reshape(-1, 1, DOF)
        return a.reshape(*lead, self.cfg.chunk, self.cfg.action_dim)

    def act(self, q: np.ndarray, q_des: np.ndarray, pos: np.ndarray | None = None,
            quat: np.ndarray | None = None, seed: int | None = None,
            steps: int | None = None, image: np.ndarray | None = None) -> np.ndarray:
        """One chunk (m, 8) ready to send: q' within the Franka limits, progress in [0, 1]."""
        return clip_chunk(self.sample(q, q_des, pos, quat, seed, steps, image))
