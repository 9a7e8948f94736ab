"""How a checkpoint's own progress behaves near the goal: its spread between noise draws.

The runner and the evaluator stop on the first chunk whose progress passes 0.9, so what
matters is the progress the policy gives a state a few seconds before a demo ends, and how
much it varies between the flow's noise draws (a wide spread stops episodes on a lucky draw).
For states ``--before`` seconds before the end of each real demo, ``--draws`` chunks are
sampled twice: with progress's flow start drawn like the joints (``--progress-noise``) and
from 0 (the default, ``calm_progress``). Printed per time before the end: the block's
distance (mm, deg) to its goal, the demos' own label, and for each way the mean, sd across
draws and share above 0.9 of the progress at the chunk's first waypoint and half a chunk ahead.

    python bench/progress_spread.py --checkpoint bench/data/policy-box-r5/ckpt-0036000.pt \\
        --demos demos30/demos            # a folder of MCAP demos, or bench_policy_lab's pickle
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
from pathlib import Path

import numpy as np
import torch

from realissim.policy.cfm import Policy
from realissim.policy.pushing import wrap
from realissim.protocol.limits import DOF
from realissim.protocol.poses import yaw_from_quat
from realissim.twind.scene import load_scene


def real_demos(path: str) -> list:
    """The real demos of a folder of recordings or of ``bench_policy_lab --export-demos``."""
    if Path(path).is_dir():
        from realissim.clients.train import load_demos

        return load_demos(path)
    with open(path, "rb") as f:
        return pickle.load(f)["real"]  # noqa: S301 - written by bench_policy_lab on our machine


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--demos", required=True, help="MCAP folder or export_demos pickle")
    p.add_argument("--scene", default="pusht.yaml")
    p.add_argument("--before", default="3,2,1,0.5,0", help="seconds before each demo's end")
    p.add_argument("--draws", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the rows here")
    a = p.parse_args()
    torch.set_num_threads(2)
    body = load_scene(a.scene).body("tblock")
    goal_xy, goal_yaw = body.goal.pos[:2], yaw_from_quat(body.goal.quat)
    ways = {"drawn": Policy.from_checkpoint(a.checkpoint, progress_noise=True),
            "from 0": Policy.from_checkpoint(a.checkpoint)}
    cfg = ways["from 0"].cfg
    mid = cfg.chunk // 2 - 1
    demos = real_demos(a.demos)
    rng = np.random.default_rng(a.seed)
    rows = []
    for before in (float(s) for s in a.before.split(",")):
        acc: dict[str, list] = {"dist": [], "yaw": [], "label": []}
        for d in demos:
            dt = float(np.median(np.diff(d.t)))
            i = max(0, len(d.t) - 1 - int(round(before / dt)))
            b = d.body_index(cfg.body)
            pos, quat = d.body_pos[i, b], d.body_quat[i, b]
            acc["dist"].append(np.linalg.norm(pos[:2] - goal_xy))
            acc["yaw"].append(abs(float(wrap(yaw_from_quat(quat) - goal_yaw))))
            span = (d.t[-1] - d.t[0]) * (1 + cfg.goal_hold)
            acc["label"].append((d.t[i] - d.t[0]) / span)
            noise = rng.standard_normal((a.draws, cfg.chunk, cfg.action_dim))
            obs = [np.repeat(x[None], a.draws, 0) for x in (d.q[i], d.q_des[i], pos, quat)]
            for name, pol in ways.items():
                pr = pol.sample(*obs, noise=noise)[..., DOF]
                for k, col in (("first", pr[:, 0]), ("mid", pr[:, mid])):
                    acc.setdefault(f"{name} {k}", []).append(
                        (col.mean(), col.std(), (col > 0.9).mean()))
        row = {"before_s": before, "dist_mm": 1000 * float(np.mean(acc["dist"])),
               "yaw_deg": math.degrees(float(np.mean(acc["yaw"]))),
               "label": float(np.mean(acc["label"]))}
        for key, vals in acc.items():
            if key not in ("dist", "yaw", "label"):
                m, s, f = np.mean(vals, axis=0)
                row[key] = {"mean": float(m), "sd": float(s), "above_0.9": float(f)}
        rows.append(row)
        cells = "  ".join(f"{k}: {v['mean']:.3f} sd {v['sd']:.3f} >0.9 {100 * v['above_0.9']:.0f}%"
                          for k, v in row.items() if isinstance(v, dict))
        print(f"{before:4.1f} s before the end: block {row['dist_mm']:5.1f} mm "
              f"{row['yaw_deg']:4.1f} deg, label "
              f"{row['label']:.2f} | {cells}")
    if a.json:
        Path(a.json).write_text(json.dumps({"checkpoint": a.checkpoint, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
