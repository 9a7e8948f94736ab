"""Flow-matching policy speed: inference latency per chunk and training steps per second.

* inference: one ``Policy.act`` call (normalise, ``--flow-steps`` Euler steps of the
  denoiser, decode, clip) for ``--infer-batch`` observations (1: as the runner calls it);
  median and p90 over ``--reps`` calls after warm-up (CUDA synchronised). On CUDA the
  flow replays as a captured graph (the default) and runs eagerly, alternated, and the
  largest difference between the two's chunks is reported.
* training: optimiser steps per second of ``train`` on a synthetic chunk dataset of
  ``--samples`` pairs (speed does not depend on the numbers), batch ``--batch``.

Networks: ``small`` is the test/CI size (32,64 / cond 64), ``default`` the
``realissim-train`` default (64,128 / cond 128).

Representations (``--reprs``): ``state`` conditions on the object pose; ``static``,
``wrist`` and ``real`` on a ``--image-size`` image through the ResNet-18 encoder
(``--vision-width`` 64 is torchvision's; the three differ only in which camera feeds
it, so their numbers agree within noise). Image latency includes resizing a
native-size frame (``--frame``, the wrist camera's 160x120) to the encoder's size,
as the runner does; it excludes the render (bench_render.py) and the transport.

    python bench/bench_policy.py --device cpu
    python bench/bench_policy.py --device cuda --reps 200 --train-steps 300
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from realissim.policy.cfm import ChunkDataset, Policy, PolicyConfig, train
from realissim.policy.cfm.images import parse_size
from realissim.policy.cfm.normalize import Normalizer
from realissim.policy.cfm.policy import make_net
from realissim.protocol.limits import DOF, Q_MAX, Q_MIN

NETS = {"small": dict(channels=(32, 64), cond_dim=64), "default": {}}


def synthetic(cfg: PolicyConfig, n: int, seed: int = 0) -> ChunkDataset:
    """Random but in-range observations and chunks (timing only)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(Q_MIN * 0.5, Q_MAX * 0.5, (n, DOF))
    quat = rng.normal(size=(n, 4))
    obs = np.concatenate([q, q + 0.01, rng.uniform(0.3, 0.7, (n, 3)), quat], 1)
    act = np.concatenate([rng.normal(0, 0.05, (n, cfg.chunk, DOF)),
                          rng.uniform(0, 1, (n, cfg.chunk, 1))], 2)
    if not cfg.images:
        return ChunkDataset(obs, act, np.zeros(n, int), "bench")
    k = max(1, n // 6)  # renders at 10 Hz beside 60 Hz states
    imgs = rng.integers(0, 256, (k, *cfg.image_size, 3), dtype=np.uint8)
    return ChunkDataset(obs[:, :2 * DOF], act, np.zeros(n, int), "bench", imgs,
                        np.arange(n) * k // n)


def sync(dev: str) -> None:
    if dev.startswith("cuda"):
        torch.cuda.synchronize()


def bench_inference(cfg: PolicyConfig, dev: str, steps: int, reps: int,
                    frame: tuple[int, int] = (120, 160), batch: int = 1) -> dict:
    """Latency of one call for ``batch`` observations; on CUDA eager and graph-replayed
    alternated (``eager_*``), with the largest difference between their chunks."""
    data = synthetic(cfg, 256)
    net = make_net(cfg)
    norms = Normalizer.fit(data.obs), Normalizer.fit(data.actions)
    modes = {"": Policy(cfg, net, *norms, dev)}
    if dev.startswith("cuda"):
        modes["eager_"] = Policy(cfg, net, *norms, dev, cuda_graphs=False)
    rows = np.arange(batch) % len(data.obs)
    q = data.obs[rows, :DOF]
    qd = data.obs[rows, DOF:2 * DOF]
    pos = quat = img = None
    if cfg.images:
        img = np.random.default_rng(0).integers(0, 256, (batch, *frame, 3), dtype=np.uint8)
    else:
        pos, quat = data.obs[rows, 14:17], data.obs[rows, 17:]
    for pol in modes.values():
        for _ in range(5):
            pol.act(q, qd, pos, quat, seed=0, steps=steps, image=img)
    ts: dict[str, list[float]] = {m: [] for m in modes}
    for k in range(reps):
        for m, pol in modes.items():
            sync(dev)
            t0 = time.perf_counter()
            pol.act(q, qd, pos, quat, seed=k, steps=steps, image=img)
            sync(dev)
            ts[m].append((time.perf_counter() - t0) * 1e3)
    out = {}
    for m, t in ts.items():
        out[m + "median_ms"] = float(np.median(t))
        out[m + "p90_ms"] = float(np.percentile(t, 90))
    if len(modes) > 1:
        a, b = (pol.act(q, qd, pos, quat, seed=7, steps=steps, image=img)
                for pol in modes.values())
        out["graph_vs_eager_max_abs"] = float(np.abs(a - b).max())
    return out


def bench_train(cfg: PolicyConfig, dev: str, steps: int, samples: int) -> float:
    data = synthetic(cfg, samples)
    with tempfile.TemporaryDirectory() as d:
        train(cfg, data, Path(d), 5, 1000, dev, progress=None)  # warm-up, then time a fresh run
        t0 = time.perf_counter()
        train(cfg, data, Path(d) / "t", steps, 10**9, dev, progress=None)
        sync(dev)
        return steps / (time.perf_counter() - t0)


def _cell(lat: dict) -> str:
    c = f"{lat['median_ms']:.2f} ({lat['p90_ms']:.2f})"
    if "eager_median_ms" in lat:
        c += f" [eager {lat['eager_median_ms']:.2f}, diff {lat['graph_vs_eager_max_abs']:.1e}]"
    return c


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--nets", default="small,default")
    p.add_argument("--reprs", default="state,wrist", help="state,static,wrist,real")
    p.add_argument("--image-size", default="96x96", help="WxH the encoder sees")
    p.add_argument("--vision-width", type=int, default=64, help="ResNet-18 first width")
    p.add_argument("--frame", default="160x120", help="WxH of the camera frame (resized)")
    p.add_argument("--image-train-steps", type=int, default=None,
                   help="training steps timed for image reprs (default --train-steps)")
    p.add_argument("--flow-steps", default="1,4,10")
    p.add_argument("--reps", type=int, default=50)
    p.add_argument("--infer-batch", type=int, default=1,
                   help="observations per inference call (1: the runner; 60: a 60-world eval)")
    p.add_argument("--train-steps", type=int, default=60)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--samples", type=int, default=4096)
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: default)")
    p.add_argument("--out", default="bench/out/policy.json")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    rows = []
    img = dict(image_size=parse_size(a.image_size), vision_width=a.vision_width)
    for repr in a.reprs.split(","):
        for name in a.nets.split(","):
            cfg = PolicyConfig(repr=repr, batch=a.batch, **NETS[name],
                               **(img if repr != "state" else {}))
            n_par = sum(x.numel() for x in make_net(cfg).parameters())
            lat = {s: bench_inference(cfg, a.device, int(s), a.reps, parse_size(a.frame),
                                      a.infer_batch)
                   for s in a.flow_steps.split(",")}
            n_train = a.image_train_steps if cfg.images and a.image_train_steps else \
                a.train_steps
            sps = bench_train(cfg, a.device, n_train, a.samples)
            rows.append({"repr": repr, "net": name, "params": n_par, "latency": lat,
                         "train_steps_s": sps, "batch": a.batch,
                         "image_size": list(cfg.image_size) if cfg.images else None})
    dev = (torch.cuda.get_device_name() if a.device.startswith("cuda")
           else f"{platform.machine()}, {os.cpu_count()} cores")
    print(f"device {a.device} ({dev}), torch {torch.__version__}, "
          f"threads {torch.get_num_threads()}, chunk 32x8, batch-{a.infer_batch} inference, "
          f"{'CUDA graph (eager) ' if a.device.startswith('cuda') else ''}images "
          f"{a.image_size} (ResNet-18 width {a.vision_width}) from {a.frame} frames")
    steps = a.flow_steps.split(",")
    head = "| repr | net | params | " + " | ".join(f"{s} steps ms (p90)" for s in steps)
    print(head + f" | train steps/s (batch {a.batch}) |")
    print("|" + "---|" * (4 + len(steps)))
    for r in rows:
        cells = " | ".join(_cell(r["latency"][s]) for s in steps)
        print(f"| {r['repr']} | {r['net']} | {r['params'] / 1e6:.2f} M | {cells} | "
              f"{r['train_steps_s']:.2f} |")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": a.device, "device_name": dev, "torch": torch.__version__,
                               "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
