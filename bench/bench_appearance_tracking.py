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
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # tests/ is a package: the loop lives there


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
            scene = tol.fitted_scene(folder, iters=args.iters, device=args.device)
        else:
            scene = None
        r = tol.run_loop(folder, correction=True, scene_path=scene)
        h = r["history_mm"]
        results[kind] = {"median_mm": round(r["median_mm"], 2),
                         "median_deg": round(r["median_deg"], 2),
                         "rest_before_push_mm": r["rest_before_mm"],
                         "rest_after_push_mm": round(r["rest_after_mm"], 2),
                         "lab_moved_mm": round(r["lab_moved_mm"], 1), "history_mm": h}
        print(kind, json.dumps(results[kind]), flush=True)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
