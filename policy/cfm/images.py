"""Images for the image representations: one resize rule, and the on-disk cache of demo renders.

Every image a policy sees passes through ``resize`` (the demos' renders, the recorded
real frames, ``render/<cam>`` at run time, the evaluator's batched renders), so training
and deployment see the same pixels for the same view. Rendering demos is the twin's job
(``twind render-demos``); this module only names, writes and reads its cache, so the
trainer (a client) and the daemon agree on it without importing each other.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

CACHE_FORMAT = "realissim-demo-renders/1"


def parse_size(text: str) -> tuple[int, int]:
    """``"96x96"`` (width x height) -> (height, width)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"image size {text!r} must be WIDTHxHEIGHT, e.g. 96x96") from None
    if min(w, h) < 1:
        raise ValueError(f"image size {text!r} must be positive")
    return h, w


def resize(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(…, H, W, 3) uint8 -> (…, h, w, 3) uint8, bilinear with antialiasing (identity at size)."""
    a = np.asarray(images)
    if a.dtype != np.uint8 or a.ndim < 3 or a.shape[-1] != 3:
        raise ValueError(f"images must be (..., H, W, 3) uint8, got {a.shape} {a.dtype}")
    h, w = size
    if a.shape[-3:-1] == (h, w):
        return a
    lead = a.shape[:-3]
    x = torch.tensor(a.reshape(-1, *a.shape[-3:])).permute(0, 3, 1, 2)  # a copy: a may be read-only
    y = F.interpolate(x.float(), size=(h, w), mode="bilinear", antialias=True,
                      align_corners=False)
    out = y.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return out.reshape(*lead, h, w, 3)


def file_hash(path: str | Path) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def demos_hash(paths: Sequence[str | Path]) -> str:
    """One hash of a set of recordings (names and contents, order-free)."""
    h = hashlib.sha256()
    for p in sorted(Path(p) for p in paths):
        h.update(f"{p.name}\0{file_hash(p)}\n".encode())
    return h.hexdigest()[:16]


def cache_path(cache_dir: str | Path, digest: str, camera: str, size: tuple[int, int]) -> Path:
    """Where the renders of demos ``digest`` by ``camera`` at ``size`` (h, w) are cached."""
    return Path(cache_dir) / f"renders-{digest}-{camera}-{size[1]}x{size[0]}.npz"


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/realissim`` (``~/.cache/realissim``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "realissim"


@dataclass(frozen=True)
class DemoImages:
    """One demo's images: ``images`` (K, h, w, 3) uint8 and, per state, the one it sees."""

    images: np.ndarray
    index: np.ndarray  # (T,) int64 into images: the newest image at or before each state

    def __post_init__(self) -> None:
        if self.images.ndim != 4 or self.images.dtype != np.uint8 or not len(self.images):
            raise ValueError(f"demo images must be (K>0, h, w, 3) uint8, got "
                             f"{self.images.shape} {self.images.dtype}")
        if self.index.ndim != 1 or (len(self.index) and (self.index.min() < 0 or
                                                          self.index.max() >= len(self.images))):
            raise ValueError("demo image index out of range")


def newest_at_or_before(t_images: np.ndarray, t_states: np.ndarray) -> np.ndarray:
    """Per state time, the index of the newest image not after it (the first before any)."""
    i = np.searchsorted(np.asarray(t_images), np.asarray(t_states) + 1e-9, side="right") - 1
    return np.clip(i, 0, len(t_images) - 1).astype(np.int64)


def save_cache(path: str | Path, meta: dict, demos: dict[str, DemoImages]) -> Path:
    """Write the renders of several demos (by recording file name) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = sorted(demos)
    arrays = {}
    for k, n in enumerate(names):
        arrays[f"images_{k}"] = demos[n].images
        arrays[f"index_{k}"] = demos[n].index
    meta = {**meta, "format": CACHE_FORMAT, "names": names}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)
    return path


def load_cache(path: str | Path) -> tuple[dict, dict[str, DemoImages]]:
    """(meta, images by recording name) of a cache written by ``save_cache``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != CACHE_FORMAT:
                raise ValueError(f"not a {CACHE_FORMAT} file")
            demos = {n: DemoImages(z[f"images_{k}"], z[f"index_{k}"].astype(np.int64))
                     for k, n in enumerate(meta["names"])}
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"{path}: not a readable render cache ({e})") from None
    return meta, demos
