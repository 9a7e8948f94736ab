"""Small state-policy checkpoints for the GPU eval bench (gpu_round8.sh), trained on this CPU.

    python bench/make_eval_checkpoints.py --steps 2000 --keep 4 --out bench/data/eval-ckpt

Records expert demos from random block poses (not the shipped eval starts) on an offline
twin, trains a small flow-matching policy, and keeps ``--keep`` evenly spaced checkpoints
reduced to their EMA weights in float16 (the bench only samples from them; ~0.65 MB each).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from realissim.clients.train import load_demos  # noqa: E402
from realissim.policy.cfm import PolicyConfig, build_dataset, train  # noqa: E402
from realissim.twind.scene import load_scene  # noqa: E402
from tests.policy_demos import record_expert_demos  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--demos", type=int, default=16)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--keep", type=int, default=4)
    p.add_argument("--channels", default="32,64")
    p.add_argument("--out", default="bench/data/eval-ckpt")
    a = p.parse_args()
    torch.set_num_threads(1)
    scene = load_scene("pusht")
    rng = np.random.default_rng(123)
    starts = [(rng.uniform(0.42, 0.62), rng.uniform(-0.1, 0.14), rng.uniform(-1.2, 1.2))
              for _ in range(a.demos)]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        record_expert_demos(scene, starts, Path(tmp) / "demos", max_sim_s=20.0)
        demos = load_demos(Path(tmp) / "demos")
        print(f"{len(demos)} successful demos of {a.demos}", file=sys.stderr)
        cfg = PolicyConfig(channels=tuple(int(c) for c in a.channels.split(",")), cond_dim=64,
                           batch=64, flow_steps=8)
        every = max(1, a.steps // a.keep)
        res = train(cfg, build_dataset(demos, cfg), Path(tmp) / "run", a.steps, every,
                    progress=sys.stderr)
        for ck in res.checkpoints[-a.keep:]:
            blob = torch.load(ck, map_location="cpu", weights_only=True)
            # only what sampling reads: the EMA weights (float16 halves the file again)
            ema = {k: v.half() if v.is_floating_point() else v
                   for k, v in blob["ema"]["model"].items()}
            blob.update(model={}, ema={"model": ema}, optimizer=None, rng={})
            torch.save(blob, out / ck.name)
    print(f"wrote {len(list(out.glob('ckpt-*.pt')))} checkpoints to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
