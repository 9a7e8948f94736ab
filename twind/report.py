"""Evaluation reports: a table, JSON, and a PNG of success vs checkpoint with intervals."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .evaluate import EvalResult


@dataclass
class Entry:
    """One evaluated policy (a checkpoint of a sweep, or a named policy)."""

    label: str
    step: int | None  # training step of a checkpoint, None for other policies
    result: EvalResult


def table(entries: list[Entry]) -> str:
    """A fixed-width table: success by ground truth and by progress, with Wilson 95 % intervals."""
    hdr = (f"{'policy':<28}{'step':>8}{'episodes':>10}{'success':>9}{'95% CI':>15}"
           f"{'progress':>10}{'95% CI':>15}{'wall s':>8}{'x real':>8}")
    lines = [hdr, "-" * len(hdr)]
    for e in entries:
        s = e.result.summary()
        g, p = s["success"], s["progress_success"]
        lines.append(f"{e.label[-28:]:<28}{'' if e.step is None else e.step:>8}"
                     f"{s['episodes']:>10}{g['rate']:>9.0%}"
                     f"{_ci(g['wilson95']):>15}{p['rate']:>10.0%}{_ci(p['wilson95']):>15}"
                     f"{s['wall_s']:>8.1f}{s['x_realtime']:>8.1f}")
    return "\n".join(lines)


def _ci(ci) -> str:
    return f"[{ci[0]:.0%}, {ci[1]:.0%}]"


def write_report(entries: list[Entry], out_dir: str | Path) -> dict[str, Path]:
    """Write ``report.json`` and ``report.png`` into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"policies": [{"label": e.label, "step": e.step, **e.result.to_json()}
                        for e in entries]}
    js = out / "report.json"
    js.write_text(json.dumps(doc, indent=2, default=_plain))
    png = out / "report.png"
    plot(entries, png)
    return {"json": js, "png": png}


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def plot(entries: list[Entry], path: str | Path, size: tuple[int, int] = (800, 480)) -> None:
    """Success rate (ground truth, and progress) per policy or training step, with intervals."""
    import cv2

    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    x0, x1, y0, y1 = 70, W - 20, 40, H - 60
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for f in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(y1 - f * (y1 - y0))
        cv2.line(img, (x0 - 4, y), (x1, y), (220, 220, 220), 1)
        cv2.putText(img, f"{f:.0%}", (10, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    steps = [e.step for e in entries]
    by_step = all(s is not None for s in steps) and len(entries) > 1
    if by_step:
        lo, hi = min(steps), max(steps)
        xs = [x0 + 30 + (s - lo) / max(hi - lo, 1) * (x1 - x0 - 60) for s in steps]
    else:
        xs = [x0 + (i + 0.5) * (x1 - x0) / len(entries) for i in range(len(entries))]
    colors = {"success": (200, 80, 0), "progress_success": (0, 140, 0)}
    for key, dx in (("success", -4), ("progress_success", 4)):
        pts = []
        for x, e in zip(xs, entries):
            s = e.result.summary()[key]
            px = int(x + dx)
            ya, yb = (int(y1 - v * (y1 - y0)) for v in s["wilson95"])
            cv2.line(img, (px, ya), (px, yb), colors[key], 1)
            py = int(y1 - s["rate"] * (y1 - y0))
            cv2.circle(img, (px, py), 4, colors[key], -1)
            pts.append((px, py))
        if by_step and len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, colors[key], 1)
    for x, e in zip(xs, entries):
        label = str(e.step) if by_step else e.label[-14:]
        cv2.putText(img, label, (int(x) - 20, y1 + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1)
    cv2.putText(img, "success (ground truth)", (x0 + 10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                colors["success"], 1)
    cv2.putText(img, "progress > threshold", (x0 + 260, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                colors["progress_success"], 1)
    cv2.putText(img, "training step" if by_step else "policy", (W // 2 - 40, H - 15),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)
