"""Demonstrations to (observation, action chunk) pairs.

A chunk at time t holds the next ``horizon`` seconds of q' resampled to ``chunk``
waypoints at t + (k+1)·H/m (the times the twin reaches them), as offsets from the
q' in force at t: the twin starts a new trajectory from that q', so a chunk continues
the command without a jump (the measured joints lag q' by centimetres in fast moves).
Progress is elapsed time over the demo's length: every demo ends at 1, at its goal. With
``PolicyConfig.virtual_progress = "remaining"`` a virtual demo (the expert from a mined
failure state, often near the goal) starts part of the way instead: mixed with real demos,
its progress counts down to 1 over the real demos' median length (or its own, if longer),
so that one state gets one progress in both sets.
``PolicyConfig.goal_hold`` appends a hold at the last state (the goal) to every demo first,
so that the progress the runner stops at (0.9) falls where the block is already there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from realissim.protocol.limits import DOF

from .config import PolicyConfig
from .images import DemoImages


@dataclass(frozen=True)
class DemoArrays:
    """One recording as the arrays the policy learns from (T states, B bodies)."""

    t: np.ndarray  # (T,) sim time, s
    q: np.ndarray  # (T, 7) measured joints
    q_des: np.ndarray  # (T, 7) q' in force
    body_names: tuple[str, ...]
    body_pos: np.ndarray  # (T, B, 3)
    body_quat: np.ndarray  # (T, B, 4) w x y z
    commands: int = 0  # trajectories the demo sent (informational)
    success: bool | None = None
    scene_hash: str = ""
    name: str = ""
    images: DemoImages | None = None  # image representations: what the camera saw per state

    def __post_init__(self) -> None:
        n = len(self.t)
        b = len(self.body_names)
        where = f"demo {self.name!r}" if self.name else "demo"
        if n < 2:
            raise ValueError(f"{where}: needs at least 2 states, has {n}")
        for field, arr, shape in (("q", self.q, (n, DOF)), ("q_des", self.q_des, (n, DOF)),
                                  ("body_pos", self.body_pos, (n, b, 3)),
                                  ("body_quat", self.body_quat, (n, b, 4))):
            if np.shape(arr) != shape:
                raise ValueError(f"{where}: {field} has shape {np.shape(arr)}, want {shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{where}: {field} holds NaN or Inf")
        if np.any(np.diff(self.t) <= 0):
            raise ValueError(f"{where}: times must increase strictly")
        if self.images is not None and len(self.images.index) != n:
            raise ValueError(f"{where}: {len(self.images.index)} image indices for {n} states")

    def body_index(self, body: str) -> int:
        """Index of ``body`` in the demo's bodies, or a clear error."""
        try:
            return self.body_names.index(body)
        except ValueError:
            raise ValueError(f"demo {self.name!r} has no body {body!r} "
                             f"(bodies: {list(self.body_names)})") from None


@dataclass(frozen=True)
class ChunkDataset:
    """Raw (unnormalised) training pairs and where they came from."""

    obs: np.ndarray  # (N, obs_dim)
    actions: np.ndarray  # (N, chunk, 8): q' offsets from the q' in force, progress
    demo: np.ndarray  # (N,) index of the source demo
    scene_hash: str
    images: np.ndarray | None = None  # (K, h, w, 3) uint8, image representations only
    image_index: np.ndarray | None = None  # (N,) the image each pair sees
    weights: np.ndarray | None = None  # (N,) sampling probabilities; None: uniform

    def __len__(self) -> int:
        return len(self.obs)


def observation(q: np.ndarray, q_des: np.ndarray, pos: np.ndarray, quat: np.ndarray,
                rotation: str = "quat") -> np.ndarray:
    """(…, 21 | 23): joints, q' in force, object position, then the orientation: the
    quaternion (w, x, y, z) with w >= 0 (±q: one turn), or ``matrix6``, its rotation matrix's
    first two columns."""
    quat = np.asarray(quat, np.float64)
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    if rotation == "matrix6":
        rot = _matrix6(quat)
    elif rotation == "quat":
        rot = np.where(quat[..., :1] < 0, -quat, quat)
    else:
        raise ValueError(f"unknown rotation {rotation!r}")
    return np.concatenate([np.asarray(q, np.float64), np.asarray(q_des, np.float64),
                           np.asarray(pos, np.float64), rot], -1)


def _matrix6(quat: np.ndarray) -> np.ndarray:
    """(…, 6): columns 0 and 1 of the rotation matrix of unit quaternions (w, x, y, z)."""
    w, x, y, z = np.moveaxis(quat, -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y),
                     2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], -1)


def lowdim_observation(q: np.ndarray, q_des: np.ndarray) -> np.ndarray:
    """(…, 14): joints and q' in force, the non-image part of an image representation."""
    return np.concatenate([np.asarray(q, np.float64), np.asarray(q_des, np.float64)], -1)


def _interp(t: np.ndarray, tq: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Linear interpolation of y (T, D) at times tq (...), held past both ends."""
    out = np.empty(tq.shape + (y.shape[1],))
    for j in range(y.shape[1]):
        out[..., j] = np.interp(tq, t, y[:, j])
    return out


def with_goal_hold(demo: DemoArrays, frac: float, length: float | None = None) -> DemoArrays:
    """The demo with ``frac`` of its length (or of ``length`` s) appended at its last state,
    held still."""
    if frac <= 0:
        return demo
    dt = float(np.median(np.diff(demo.t)))
    own = float(demo.t[-1] - demo.t[0])
    k = int(round(frac * (own if length is None else length) / dt))
    if k < 1:
        return demo

    def hold(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a, np.repeat(a[-1:], k, axis=0)])

    images = demo.images
    if images is not None:
        images = dataclasses.replace(images, index=hold(images.index))
    t = np.concatenate([demo.t, demo.t[-1] + dt * np.arange(1, k + 1)])
    return dataclasses.replace(demo, t=t, q=hold(demo.q), q_des=hold(demo.q_des),
                               body_pos=hold(demo.body_pos), body_quat=hold(demo.body_quat),
                               images=images)


def demo_chunks(demo: DemoArrays, cfg: PolicyConfig,
                span: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Observations (T, obs_dim) and action chunks (T, chunk, 8) of one demo; progress
    reaches 1 at its end, rising over ``span`` s (default: its length, 0 at its start)."""
    if cfg.images:
        obs = lowdim_observation(demo.q, demo.q_des)
    else:
        i = demo.body_index(cfg.body)
        obs = observation(demo.q, demo.q_des, demo.body_pos[:, i], demo.body_quat[:, i],
                          cfg.rotation)
    t0, t1 = float(demo.t[0]), float(demo.t[-1])
    ts = demo.t[:, None] + (np.arange(cfg.chunk) + 1) * (cfg.horizon / cfg.chunk)
    q_future = _interp(demo.t, ts, demo.q_des)  # (T, m, 7)
    if span is None:
        progress = np.clip((ts - t0) / (t1 - t0), 0.0, 1.0)
    else:
        progress = np.clip(1.0 - (t1 - ts) / span, 0.0, 1.0)
    act = np.concatenate([q_future - demo.q_des[:, None, :], progress[..., None]], -1)
    return obs, act


def _length(d: DemoArrays) -> float:
    return float(d.t[-1] - d.t[0])


def build_dataset(demos: Sequence[DemoArrays], cfg: PolicyConfig,
                  nreal: int | None = None) -> ChunkDataset:
    """Every state of every demo becomes one pair; all demos must share one scene. Demos
    from index ``nreal`` on are virtual: with ``cfg.virtual_progress`` "remaining" their
    progress is measured against the median length of the real ones before them."""
    if not demos:
        raise ValueError("no demonstrations")
    hashes = {d.scene_hash for d in demos}
    if len(hashes) != 1:
        raise ValueError(f"demos come from different scenes: {sorted(hashes)}")
    nreal = len(demos) if nreal is None else nreal
    ref = (float(np.median([_length(d) for d in demos[:nreal]]))
           if nreal and cfg.virtual_progress == "remaining" else None)
    obs, act, src, imgs, iidx = [], [], [], [], []
    base = 0
    for k, d in enumerate(demos):
        if k < nreal or ref is None:
            d = with_goal_hold(d, cfg.goal_hold)
            o, a = demo_chunks(d, cfg)
        else:
            length = max(ref, _length(d))
            held = with_goal_hold(d, cfg.goal_hold, length)
            # the hold in seconds as a real demo of that length gets it
            o, a = demo_chunks(held, cfg, length + _length(held) - _length(d))
            d = held
        obs.append(o)
        act.append(a)
        src.append(np.full(len(o), k))
        if cfg.images:
            if d.images is None:
                raise ValueError(f"demo {d.name!r} has no images for representation "
                                 f"{cfg.repr!r}")
            if d.images.images.shape[1:3] != cfg.image_size:
                raise ValueError(f"demo {d.name!r}: images of {d.images.images.shape[1:3]}, "
                                 f"the policy wants {cfg.image_size}")
            imgs.append(d.images.images)
            iidx.append(d.images.index + base)
            base += len(d.images.images)
    images = np.concatenate(imgs) if cfg.images else None
    index = np.concatenate(iidx) if cfg.images else None
    return ChunkDataset(np.concatenate(obs), np.concatenate(act), np.concatenate(src),
                        hashes.pop(), images, index)


def build_mixed_dataset(real: Sequence[DemoArrays], virtual: Sequence[DemoArrays],
                        cfg: PolicyConfig, virtual_weight: float | None = None) -> ChunkDataset:
    """Real and virtual demos (recorded on an offline twin from mined failure states) in one
    set; a training batch draws a virtual pair with probability ``virtual_weight`` (None:
    in proportion to the pairs, as one plain set). Demo indices: real first, then virtual."""
    if virtual_weight is not None and not 0.0 <= virtual_weight <= 1.0:
        raise ValueError(f"virtual weight {virtual_weight} must lie in [0, 1]")
    if not real and not virtual:
        raise ValueError("no demonstrations")
    if virtual_weight is not None and ((virtual_weight > 0 and not virtual)
                                       or (virtual_weight < 1 and not real)):
        raise ValueError(f"virtual weight {virtual_weight} needs both real and virtual demos")
    data = build_dataset(list(real) + list(virtual), cfg, len(real))
    if virtual_weight is None:
        return data
    is_virtual = data.demo >= len(real)
    nv = int(is_virtual.sum())
    nr = len(data) - nv
    w = np.where(is_virtual, virtual_weight / max(nv, 1), (1.0 - virtual_weight) / max(nr, 1))
    return dataclasses.replace(data, weights=w / w.sum())


def batch_indices(data: ChunkDataset, batch: int, generator):
    """A training batch's row indices (torch, CPU): uniform, or by ``data.weights``."""
    import torch

    n = min(batch, len(data))
    if data.weights is None:
        return torch.randint(len(data), (n,), generator=generator)
    w = torch.as_tensor(data.weights, dtype=torch.float64)
    return torch.multinomial(w, n, replacement=True, generator=generator)
