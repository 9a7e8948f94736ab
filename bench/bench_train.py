"""Training speed of the state policy: eager steps against CUDA-graph-replayed ones.

Each (net, batch) row times ``train`` eagerly and graphed on the same synthetic dataset in
the same process (a fresh run each, after one warm-up run of each mode), and reports the
steps per second of both, their ratio, and the mean loss of the last 100 steps of each (the
two draw different batches, so the losses agree only in level: a graph that trained
nothing would show a loss that stays at the start's). ``train`` turns cuDNN's timed algorithm
choice on for CUDA (the eighteenth session measured both: bench/RESULTS.md).

    python bench/bench_train.py --device cuda --steps 2000 --out $OUT/train.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_policy import synthetic  # bench/ is the script's folder

from realissim.policy.cfm import PolicyConfig, train

NETS = {"default": {}, "medium": dict(channels=(128, 256), cond_dim=256)}


def timed(cfg: PolicyConfig, data, dev: str, steps: int, graph: bool) -> tuple[float, float]:
    """(steps per second, mean loss of the last 100 steps) of one fresh run."""
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = train(cfg, data, Path(d), steps, 10**9, dev, progress=None, graph=graph)
        torch.cuda.synchronize() if dev.startswith("cuda") else None
        wall = time.perf_counter() - t0
    return steps / wall, float(np.mean(res.losses[-100:]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--nets", default="default,medium")
    p.add_argument("--batches", default="128,512")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--samples", type=int, default=40000, help="chunks in the synthetic set")
    p.add_argument("--out", default="bench/out/train.json")
    a = p.parse_args()
    rows = []
    for name in a.nets.split(","):
        for b in (int(x) for x in a.batches.split(",")):
            cfg = PolicyConfig(batch=b, **NETS[name])
            data = synthetic(cfg, a.samples)
            graphs = (False, True) if a.device.startswith("cuda") else (False,)
            for g in graphs:  # warm-up: cuDNN's choices, the allocator, lazy CUDA state
                timed(cfg, data, a.device, 20, g)
            r = {"net": name, "batch": b}
            for g in graphs:
                sps, loss = timed(cfg, data, a.device, a.steps, g)
                r["graph" if g else "eager"] = {"steps_s": sps, "loss_last100": loss}
            if len(graphs) > 1:
                r["ratio"] = r["graph"]["steps_s"] / r["eager"]["steps_s"]
            rows.append(r)
            print(json.dumps(r), flush=True)
    dev = torch.cuda.get_device_name() if a.device.startswith("cuda") else "cpu"
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"device": dev, "torch": torch.__version__,
                                       "steps": a.steps, "rows": rows}, indent=1))
    print(f"{dev}: net | batch | eager steps/s | graphed steps/s | ratio")
    for r in rows:
        g = r.get("graph", {}).get("steps_s", float("nan"))
        print(f"{r['net']} | {r['batch']} | {r['eager']['steps_s']:.1f} | {g:.1f} | "
              f"{r.get('ratio', float('nan')):.2f}")


if __name__ == "__main__":
    main()
