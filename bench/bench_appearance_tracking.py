"""Online tracking of the lab's block with the procedural vs a fitted appearance (issue 14).

Fits the appearance (``twind.scenebuild.appearance``) to the lab's three cameras at the
loop's image size (the block at the lab's start pose, the arm at q_init), then runs the
loop of tests/test_online_lab.py (twind --lockstep, realissim-lab, the follower; a 7 cm
push) once with the procedural Gaussians and once with the fitted ones, and prints the
median position / yaw error against the lab's truth and the error before the push (~4 s
in) and at rest after it (a pose-dependent bias shows as the two differing).

    python bench/bench_appearance_tracking.py                 # 2 cores: ~2 min fit + 2 loops
    python bench/bench_appearance_tracking.py --iters 300 --device cuda
    python bench/bench_appearance_tracking.py --only fitted   # skip the procedural loop

Each loop is 30 s of sim time in lockstep (several minutes on a shared 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # tests/ is a package: the loop lives there


def lab_capture(width: int, height: int, block_offset):
    """The lab's views at its start (block offset as in the loop), and the block's pose."""
    from realissim.clients.lab import Lab
    from realissim.clients.lab.config import load_config
    from realissim.twind.scene import yaw_from_quat

    cfg = load_config().with_overrides(width=width, height=height, shadows=False,
                                       block_offset=tuple(block_offset))
    with Lab(cfg) as lab:
        tr = lab.truth()
        pos, quat = tr.bodies.pos[0], tr.bodies.quat[0]
        cap = lab.capture()
    return cap, (float(pos[0]), float(pos[1]), float(yaw_from_quat(quat)))


def fitted_scene(folder: Path, width: int, height: int, iters: int, device: str,
                 block_offset) -> Path:
    """Fit the appearance; write the loop's scene naming it; returns the scene's path."""
    from realissim.clients.lab.config import load_config
    from realissim.twind.render.gaussians import save_appearance
    from realissim.twind.scene import load_scene, parse_scene, with_real_cameras
    from realissim.twind.scenebuild.appearance import AppearanceOptions, fit_appearance

    cap, pose = lab_capture(width, height, block_offset)
    base = yaml.safe_load(load_scene("pusht").source)
    d = dict(base)
    t = load_config().table
    d["ground"] = dict(base["ground"], center=list(t.center), size=[s / 2 for s in t.size])
    d["bodies"] = [dict(base["bodies"][0], init_pose={"pos": [pose[0], pose[1], 0.0],
                                                        "yaw_deg": math.degrees(pose[2])})]
    fit = fit_appearance(cap, parse_scene(yaml.safe_dump(d), "fit.yaml"),
                         AppearanceOptions(iters=iters, device=device))
    print("fit PSNR (train):", {n: round(v, 2) for n, v in fit.psnr_after.items()})
    npz = save_appearance(fit.parts, folder / "appearance" / "lab.npz")
    loop = yaml.safe_load(with_real_cameras(load_scene("pusht").source, width, height))
    loop["appearance"] = str(Path(npz).resolve())
    out = folder / "pusht_fitted.yaml"
    out.write_text(yaml.safe_dump(loop, sort_keys=False))
    return out


def main(argv=None) -> int:
    from tests import test_online_lab as tol

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=150)
    ap.add_argument("--device", default="cpu", help="torch device of the fit")
    ap.add_argument("--only", choices=("procedural", "fitted"), default=None)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_appearance_"))
    results = {}
    runs = [k for k in ("procedural", "fitted") if args.only in (None, k)]
    for kind in runs:
        folder = tmp / kind
        folder.mkdir()
        if kind == "fitted":
            path = fitted_scene(folder, tol.W, tol.H, args.iters, args.device, tol.BLOCK_OFFSET)
            tol.small_scene = lambda _tmp, p=path: str(p)  # the loop's scene: this one
        r = tol.run_loop(folder, correction=True)
        h = r["history_mm"]
        results[kind] = {"median_mm": round(r["median_mm"], 2),
                         "median_deg": round(r["median_deg"], 2),
                         # ~4 s in: corrected, the pusher still descending behind the stem
                         "before_push_mm": h[2] if len(h) > 2 else None,
                         "rest_after_push_mm": round(r["final_mm"], 2),
                         "lab_moved_mm": round(r["lab_moved_mm"], 1), "history_mm": h}
        print(kind, json.dumps(results[kind]), flush=True)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
