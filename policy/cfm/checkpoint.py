"""Checkpoint files: weights, EMA, optimiser, config, normalisation, step, loss, scene hash."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from .config import PolicyConfig

FORMAT = "realissim-cfm/1"


class CheckpointMismatch(ValueError):
    """A checkpoint that does not fit what the caller has (representation, scene or shape)."""


def save_checkpoint(path: str | Path, *, config: PolicyConfig, model: dict, ema: dict,
                    optimizer: dict | None, normalizer: dict, step: int, loss: float,
                    scene_hash: str, rng: dict | None = None) -> Path:
    """Write atomically (a crash mid-write leaves the previous file intact)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "config": config.to_dict(), "model": model, "ema": ema,
            "optimizer": optimizer, "normalizer": normalizer, "step": int(step),
            "loss": float(loss), "scene_hash": str(scene_hash), "rng": rng or {}}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, *, repr: str | None = None, scene_hash: str | None = None,
                    config: PolicyConfig | None = None, camera: str | None = None,
                    image_size: tuple[int, int] | None = None) -> dict[str, Any]:
    """Read a checkpoint; refuse one of another representation, scene, camera, image size or
    shape."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a torn or foreign file: say which and why
        raise CheckpointMismatch(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointMismatch(f"{path}: not a {FORMAT} checkpoint")
    cfg = PolicyConfig.from_dict(blob["config"])
    blob["config"] = cfg
    if repr is not None and cfg.repr != repr:
        raise CheckpointMismatch(f"{path}: trained on representation {cfg.repr!r}, "
                                 f"not {repr!r}")
    if camera is not None and cfg.camera != camera:
        raise CheckpointMismatch(f"{path}: trained on camera {cfg.camera or None!r}, "
                                 f"not {camera!r}")
    if image_size is not None and (not cfg.images or cfg.image_size != tuple(image_size)):
        have = f"{cfg.image_size[1]}x{cfg.image_size[0]}" if cfg.images else "no images"
        raise CheckpointMismatch(f"{path}: trained on images of {have}, not "
                                 f"{image_size[1]}x{image_size[0]}")
    if scene_hash is not None and blob["scene_hash"] != scene_hash:
        raise CheckpointMismatch(f"{path}: trained on scene {blob['scene_hash']!r}, this is "
                                 f"scene {scene_hash!r}")
    if config is not None:
        have, want = cfg.shape_signature(), config.shape_signature()
        diff = {k: (have[k], want[k]) for k in have if have[k] != want[k]}
        if diff:
            raise CheckpointMismatch(f"{path}: shape differs (checkpoint, wanted): {diff}")
    return blob


def deploy_copy(src: str | Path, dst: str | Path) -> Path:
    """Write ``src`` as a deploy copy: its EMA weights as the model, no optimiser state (a
    quarter of the size; it loads for eval and the runner, and training resumes from it with a
    fresh optimiser)."""
    blob = torch.load(Path(src), map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointMismatch(f"{src}: not a {FORMAT} checkpoint")
    blob["model"], blob["optimizer"] = blob["ema"]["model"], None
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, dst)
    return dst
