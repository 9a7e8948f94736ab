"""Per-kernel device time of one correction refinement (plain launches), for tuning.

    python bench/profile_correction.py --device cuda --out $OUT/profile.txt
    python bench/profile_correction.py --device cuda --paths old,new --out $OUT/profile.txt

``--paths``: the refinement's launch paths profiled in turn in one call (``old`` the
reference, ``new`` tile culling + fused loss + batched memsets, ``estimator.TickPath``);
the last lines compare their device time, launches and memsets per refinement.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np


def profile(path: str, a) -> tuple[list[str], dict[str, float]]:
    """The per-kernel table of one path and its totals per refinement."""
    import warp as wp
    from bench_online import scene_for

    from realissim.twind.correction import VisualCorrector
    from realissim.twind.physics.mujoco_backend import MujocoPhysics

    scene = scene_for(a.width, a.height, a.iterations)
    phys = MujocoPhysics(scene)
    corr = VisualCorrector(scene, phys.model, phys.idx, device=a.device, path=path).estimator
    st = phys.state()
    lp, lq = phys.link_poses()
    corr._stage_links(lp[0], lq[0])
    com, quat = corr.twin_pose(st.body_pos[0], st.body_quat[0])
    w = np.ones(corr.C, np.float32)
    corr._run_tick(w, com, quat, True, True, static=True)  # compile, warm
    corr.tick_in.assign(corr.inputs.pack(w, com, quat, False))
    totals: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    memsets = 0
    for _ in range(a.reps):
        with wp.ScopedTimer("refine", print=False, synchronize=True,
                            cuda_filter=wp.TIMING_ALL) as t:
            corr._refine_static_ops()
        for r in t.timing_results:
            totals[r.name] += r.elapsed
            counts[r.name] += 1
            memsets += r.filter == wp.TIMING_MEMSET
    lines = [f"path {corr.path.name}", f"{'kernel/op':60s} {'ms/refine':>10s} {'calls':>6s}"]
    for k in sorted(totals, key=totals.get, reverse=True):
        lines.append(f"{k[:60]:60s} {totals[k] / a.reps:10.4f} {counts[k] // a.reps:6d}")
    ms = sum(totals.values()) / a.reps
    lines.append(f"{'sum':60s} {ms:10.4f}")
    ops = sum(counts.values()) // a.reps
    return lines, {"ms": ms, "ops": ops, "memsets": memsets // a.reps}


def main() -> None:
    """Command line entry."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=270)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--paths", default="new", help="e.g. old,new (estimator.TickPath specs)")
    ap.add_argument("--out", default="bench/out/profile.txt")
    a = ap.parse_args()
    lines, summary = [], []
    for path in a.paths.split(","):
        table, tot = profile(path, a)
        lines += table + [""]
        summary.append(f"{table[0][5:]:12s} {tot['ms']:10.4f} ms device  {tot['ops']:4d} ops "
                       f"({tot['memsets']} memsets) per refinement")
    lines += ["per refinement with static redraw, plain launches:", *summary]
    print("\n".join(lines))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
