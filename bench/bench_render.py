"""Render benchmark: the warp rasterizer (and gsplat when it imports) on the PushT cell and
random scenes, forward and forward+backward, with an analytic floor.

    python bench/bench_render.py --device cuda --out bench/out/render.json
    python bench/bench_render.py --device cpu --sizes 2000 --width 120 --height 68  # smoke

Cases: the PushT scene's Gaussians posed at the initial state, and random Gaussians
(--sizes) spread over the cell, all seen by the scene's three real cameras. Each is
timed through the warp-level API (buffers reused) and, on CUDA, replayed from a
captured CUDA graph; gsplat (1.5.x, JIT-compiled on first use) gets the same inputs
through torch and its max pixel difference to ours is reported.

Analytic floor (forward + backward), with n = Gaussian-tile overlaps, P = C*G
projected records, X = C*H*W pixels, and pairs = 256*n (every pixel of a tile
against every Gaussian of its list, an upper bound: early termination trims it):

  bytes  = G*112          inputs read twice + gradients written (means, quats, scales,
                          opacities, colors: 56 B each way)
         + P*148          records written/read by projection, read by both raster
                          passes (40 B), and their gradients (40 B atomics)
         + n*(12 + 24*s)  keys+values emitted, then s radix passes reading and writing
                          them (s = ceil(key bits / 8))
         + n*(44*2 + 40)  per tile-Gaussian: value + record gathered by forward and
                          backward, one block-reduced gradient atomic
         + X*72           per pixel: bg, outputs, T, last index (fwd), their reads and
                          the output gradients (bwd)
  flops  = pairs*(24 + 60) ~24 FLOP per pair forward, ~60 backward
  floor  = max(bytes / BW, flops / PEAK)    (H100 SXM: 3.35 TB/s, 67 TFLOP/s FP32)

The real limit is latency and atomics, not this floor: the table shows both.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from realissim.twind.render.gaussians import build_scene_gaussians, world_gaussians
from realissim.twind.render.projection import DEPTH_BITS
from realissim.twind.render.rasterizer import Rasterizer
from realissim.twind.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]


def scene_cameras(scene, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """View matrices and intrinsics of the real cameras, intrinsics scaled to width x height."""
    cams = [c for c in scene.cameras if c.real]
    V = np.stack([np.linalg.inv(c.T) for c in cams]).astype(np.float32)
    Ks = []
    for c in cams:
        K = c.K.copy()
        K[0] *= width / c.width
        K[1] *= height / c.height
        Ks.append(K)
    return V, np.stack(Ks).astype(np.float32)


def pusht_case(scene) -> list[np.ndarray]:
    """The shipped scene's Gaussians at the initial state."""
    from realissim.twind.physics.mujoco_backend import MujocoPhysics

    phys = MujocoPhysics(scene)
    g = build_scene_gaussians(scene, phys.model, phys.idx)
    pos, quat = phys.link_poses()
    means, quats = world_gaussians(g, pos[0], quat[0])
    return [a.astype(np.float32) for a in (means, quats, g.scale, g.opacity, g.color)]


def random_case(G: int, seed: int = 0) -> list[np.ndarray]:
    """G random Gaussians over the block's workspace, 2-15 mm, random orientation."""
    rng = np.random.default_rng(seed)
    means = rng.uniform([0.25, -0.35, 0.0], [0.85, 0.35, 0.3], (G, 3))
    quats = rng.normal(size=(G, 4))
    scales = np.exp(rng.uniform(np.log(0.002), np.log(0.015), (G, 3)))
    opac = rng.uniform(0.2, 1.0, G)
    colors = rng.uniform(0.0, 1.0, (G, 3))
    return [a.astype(np.float32) for a in (means, quats, scales, opac, colors)]


def _sync(device) -> None:
    wp.synchronize_device(device)


def time_it(fn, device, iters: int, warmup: int) -> float:
    """Mean seconds per call of fn() over iters calls after warmup calls."""
    for _ in range(warmup):
        fn()
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    _sync(device)
    return (time.perf_counter() - t0) / iters


def floor_model(G: int, C: int, X: int, n: int, pairs: int, ntiles: int, bw: float,
                peak: float) -> dict:
    """Bytes, FLOPs and the roofline floor of one forward+backward (see the module doc)."""
    passes = math.ceil((DEPTH_BITS + int(ntiles).bit_length()) / 8)
    P = C * G
    nbytes = G * 112 + P * 148 + n * (12 + 24 * passes) + n * (44 * 2 + 40) + X * 72
    flops = pairs * (24 + 60)
    return {"bytes": int(nbytes), "flops": int(flops), "sort_passes": passes,
            "floor_s": max(nbytes / bw, flops / peak)}


def bench_warp(arrays, V, Ks, W, H, device, iters, warmup, graphs: bool) -> dict:
    G, C = len(arrays[0]), len(V)
    d = wp.get_device(device)
    ins = [wp.array(a, dtype=t, device=d)
           for a, t in zip(arrays, (wp.vec3, wp.vec4, wp.vec3, wp.float32, wp.vec3))]
    rng = np.random.default_rng(1)
    g_rgb = wp.array(rng.uniform(-1, 1, (C * H * W, 3)).astype(np.float32), dtype=wp.vec3,
                     device=d)
    g_a = wp.array(rng.uniform(-1, 1, C * H * W).astype(np.float32), dtype=float, device=d)
    g_z = wp.array(rng.uniform(-1, 1, C * H * W).astype(np.float32), dtype=float, device=d)
    r = Rasterizer(G, C, W, H, device=d)
    r.set_cameras(V, Ks)
    r.forward(*ins)
    res = {"isect": r.num_intersections(), "pairs": r.tile_pairs(), "ntiles": r.ntiles}
    res["fwd_s"] = time_it(lambda: r.forward(*ins), d, iters, warmup)

    def fb():
        r.forward(*ins)
        r.backward(g_rgb, g_a, g_z)

    res["fwdbwd_s"] = time_it(fb, d, iters, warmup)
    out = r.forward(*ins)
    res["images"] = [o.numpy() for o in out]
    if graphs and d.is_cuda:
        rc = Rasterizer(G, C, W, H, device=d, capturable=True,
                        capacity=int(res["isect"] * 1.25) + 4096)
        rc.set_cameras(V, Ks)
        rc.forward(*ins)  # load modules before capture
        rc.backward(g_rgb, g_a, g_z)
        with wp.ScopedCapture(device=d) as cap_f:
            rc.forward(*ins)
        with wp.ScopedCapture(device=d) as cap_fb:
            rc.forward(*ins)
            rc.backward(g_rgb, g_a, g_z)
        res["graph_fwd_s"] = time_it(lambda: wp.capture_launch(cap_f.graph), d, iters, warmup)
        res["graph_fwdbwd_s"] = time_it(lambda: wp.capture_launch(cap_fb.graph), d, iters,
                                        warmup)
        res["graph_overflow"] = rc.overflowed()
    return res


def bench_gsplat(arrays, V, Ks, W, H, iters, warmup) -> dict | None:
    """gsplat.rasterization on the same inputs (CUDA only); None when it is unavailable."""
    try:
        import gsplat
        import torch
    except Exception as e:  # noqa: BLE001 - any import failure means "not available"
        return {"error": f"gsplat unavailable: {type(e).__name__}: {e}"}
    if not torch.cuda.is_available():
        return {"error": "gsplat needs torch with CUDA"}
    dev = "cuda"
    ts = [torch.tensor(a, device=dev, requires_grad=True) for a in arrays]
    Vt, Kt = torch.tensor(V, device=dev), torch.tensor(Ks, device=dev)

    def fwd():
        return gsplat.rasterization(*ts, Vt, Kt, W, H, near_plane=0.01, far_plane=100.0,
                                    eps2d=0.3, packed=False, render_mode="RGB+ED")

    img, alpha, _ = fwd()
    w = torch.rand_like(img)

    def fb():
        img, alpha, _ = fwd()
        ((img * w).sum() + alpha.sum()).backward()

    def timed(fn):
        for _ in range(warmup):
            fn()
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(iters):
            fn()
        torch.cuda.synchronize()
        return (time.perf_counter() - t0) / iters

    with torch.no_grad():
        t_f = timed(fwd)
    t_fb = timed(fb)
    img, alpha, _ = fwd()
    return {"version": getattr(gsplat, "__version__", "?"), "fwd_s": t_f, "fwdbwd_s": t_fb,
            "rgb": img[..., :3].detach().cpu().numpy(),
            "alpha": alpha[..., 0].detach().cpu().numpy()}


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True, check=True).stdout.strip()
    except Exception:  # noqa: BLE001
        return "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda" if wp.get_cuda_device_count() else "cpu")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "bench_render.json"))
    ap.add_argument("--sizes", default="20000,60000,200000",
                    help="random scene sizes (comma separated); empty for none")
    ap.add_argument("--no-pusht", action="store_true", help="skip the PushT scene case")
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=270)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--no-gsplat", action="store_true")
    ap.add_argument("--no-graphs", action="store_true")
    ap.add_argument("--results-md", default="",
                    help="also append the table to this markdown file (e.g. bench/RESULTS.md)")
    ap.add_argument("--bw", type=float, default=3.35e12, help="memory bandwidth, B/s")
    ap.add_argument("--peak", type=float, default=67e12, help="FP32 peak, FLOP/s")
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    W, H = args.width, args.height
    scene = load_scene("pusht")
    V, Ks = scene_cameras(scene, W, H)
    cases = [] if args.no_pusht else [("pusht", pusht_case(scene))]
    cases += [(f"random{int(s) // 1000}k" if int(s) >= 1000 else f"random{s}",
               random_case(int(s))) for s in args.sizes.split(",") if s.strip()]
    rows = []
    for name, arrays in cases:
        G = len(arrays[0])
        r = bench_warp(arrays, V, Ks, W, H, device, args.iters, args.warmup,
                       not args.no_graphs)
        fl = floor_model(G, len(V), len(V) * W * H, r["isect"], r["pairs"], r["ntiles"],
                         args.bw, args.peak)
        row = {"case": name, "G": G, "cameras": len(V), "width": W, "height": H,
               **{k: v for k, v in r.items() if k != "images"}, **fl}
        if device.is_cuda and not args.no_gsplat:
            gs = bench_gsplat(arrays, V, Ks, W, H, args.iters, args.warmup)
            if gs and "error" not in gs:
                row["gsplat_version"] = gs["version"]
                row["gsplat_fwd_s"], row["gsplat_fwdbwd_s"] = gs["fwd_s"], gs["fwdbwd_s"]
                rgb = r["images"][0].reshape(len(V), H, W, 3)
                row["max_abs_rgb_vs_gsplat"] = float(np.abs(rgb - gs["rgb"]).max())
                row["mean_abs_rgb_vs_gsplat"] = float(np.abs(rgb - gs["rgb"]).mean())
            elif gs:
                row["gsplat_error"] = gs["error"]
        rows.append(row)

    ms = lambda v: f"{v * 1e3:.3f}" if isinstance(v, float) else "-"  # noqa: E731
    head = ["case", "G", "isect", "fwd ms", "f+b ms", "graph f", "graph fb", "gsplat f",
            "gsplat fb", "floor us", "MB", "GFLOP"]
    table = [[r["case"], str(r["G"]), str(r["isect"]), ms(r["fwd_s"]), ms(r["fwdbwd_s"]),
              ms(r.get("graph_fwd_s")), ms(r.get("graph_fwdbwd_s")), ms(r.get("gsplat_fwd_s")),
              ms(r.get("gsplat_fwdbwd_s")), f"{r['floor_s'] * 1e6:.1f}",
              f"{r['bytes'] / 1e6:.1f}", f"{r['flops'] / 1e9:.2f}"] for r in rows]
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    title = (f"device: {device.name} ({device.alias}), warp {wp.__version__}, "
             f"{W}x{H} x {len(V)} cams")
    print(title)
    print("  ".join(h.rjust(w) for h, w in zip(head, widths)))
    for r, t in zip(rows, table):
        print("  ".join(c.rjust(w) for c, w in zip(t, widths)))
        if "gsplat_error" in r:
            print(f"  gsplat: {r['gsplat_error']}")
        if "max_abs_rgb_vs_gsplat" in r:
            print(f"  rgb vs gsplat: max {r['max_abs_rgb_vs_gsplat']:.4f}, "
                  f"mean {r['mean_abs_rgb_vs_gsplat']:.5f}")
    meta = {"device": device.name, "alias": device.alias, "warp": wp.__version__,
            "commit": git_commit(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "python": sys.version.split()[0], "iters": args.iters, "bw": args.bw,
            "peak": args.peak}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=1)
    print(f"wrote {args.out}")
    if args.results_md:
        with open(args.results_md, "a") as f:
            f.write(f"\n### bench_render: {title}\n\ncommit {meta['commit']}, {meta['date']}\n\n")
            f.write("| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n")
            for t in table:
                f.write("| " + " | ".join(t) + " |\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
