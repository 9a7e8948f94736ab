"""The report of an appearance fit: per view a PNG (view | render | |difference|), the PSNR
of every view before and after (``psnr.yaml``), and a Rerun recording when rerun imports."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from .appearance import AppearanceFit


def grid(view: np.ndarray, render: np.ndarray) -> np.ndarray:
    """(H, 3W, 3) uint8: the view, the render and their absolute difference side by side."""
    diff = np.abs(view.astype(np.int16) - render.astype(np.int16)).astype(np.uint8)
    return np.concatenate([view, render, diff], axis=1)


def psnr_table(fit: AppearanceFit) -> dict:
    """The PSNR section of the report: per view its role, dB before and after."""
    return {"views": {n: {"role": "held-out" if n in fit.holdout else "train",
                          "psnr_before_db": round(fit.psnr_before[n], 2),
                          "psnr_after_db": round(fit.psnr_after[n], 2),
                          "psnr_seen_db": round(fit.psnr_seen[n], 2),
                          "seen_fraction": round(fit.seen_fraction[n], 3)} for n in fit.views},
            "iterations": len(fit.loss), "links_fitted": bool(fit.links_fitted),
            "final_loss": round(fit.loss[-1], 5) if fit.loss else None,
            "shown_fraction": {k: round(v, 3) for k, v in fit.shown.items()}}


def write_report(fit: AppearanceFit, folder: str | Path) -> list[Path]:
    """Write ``<view>.png`` per view, ``psnr.yaml`` and (rerun importable) ``appearance.rrd``
    into ``folder``; returns the paths written."""
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for n, view in fit.views.items():
        p = folder / f"{n}.png"
        if not cv2.imwrite(str(p), grid(view, fit.after[n])[..., ::-1]):
            raise OSError(f"cannot write {p}")
        out.append(p)
    p = folder / "psnr.yaml"
    p.write_text(yaml.safe_dump(psnr_table(fit), sort_keys=False))
    out.append(p)
    rrd = _rerun(fit, folder / "appearance.rrd")
    return out + ([rrd] if rrd else [])


def _rerun(fit: AppearanceFit, path: Path) -> Path | None:
    try:
        import rerun as rr
    except ImportError:
        return None
    rec = rr.RecordingStream("realissim_appearance")
    rec.save(str(path))  # the file sink first: nothing is buffered in memory
    for n, view in fit.views.items():
        rec.log(f"{n}/view", rr.Image(view))
        rec.log(f"{n}/procedural", rr.Image(fit.before[n]))
        rec.log(f"{n}/fitted", rr.Image(fit.after[n]))
        rec.log(f"{n}/difference", rr.Image(grid(view, fit.after[n])[:, 2 * view.shape[1]:]))
    rec.flush()
    return path
