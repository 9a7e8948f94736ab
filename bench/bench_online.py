"""The whole online tick with visual correction: frames in, corrected physics out, in Hz.

One twin (1 world) with the PushT scene's three real cameras (480x270 by default),
``iterations`` correction iterations per tick and 8 physics substeps, fed frames
rendered at a displaced "true" pose so every tick does real work. Reports the
phases of the tick (correct, physics, state), the achieved rate, and the analytic
floor of the correction (bytes moved per tick / memory bandwidth).

    python bench/bench_online.py --device cuda --backends mujoco,mujoco-warp
    python bench/bench_online.py --device cuda --move-robot   # arm moving: static redraws
    python bench/bench_online.py --device cpu --width 96 --height 54 --ticks 20   # smoke
    python bench/bench_online.py --device cuda --paths old,new   # before/after, one call

``--paths`` times the refinement's launch paths one after the other in the same process
(``old``: the reference path; ``new``: tile culling, fused loss, batched memsets; or
features joined by ``+``, see ``estimator.TickPath``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import yaml


def scene_for(width: int, height: int, iterations: int):
    """The shipped PushT scene with the real cameras resized."""
    from realissim.twind.scene import load_scene, parse_scene, with_real_cameras

    d = yaml.safe_load(with_real_cameras(load_scene("pusht").source, width, height))
    d["correction"]["iterations"] = iterations
    return parse_scene(yaml.safe_dump(d))


# flops per pixel-Gaussian pair visited: conic evaluation, exp and blend forward;
# its adjoint (alpha, colour, conic, mean gradients and their block reduction) backward
FWD_FLOPS, BWD_FLOPS = 30, 80


def floor_model(nd: int, ns: int, C: int, npix: int, iters: int, bw: float,
                dyn_pairs: int, static_pairs: int, flops: float) -> dict:
    """Bytes and FLOPs per tick of the correction and the time each costs at peak."""
    per_iter = (nd * 56 * 2  # dynamic Gaussians in, gradients out
                + C * npix * (12 * 4 + 8))  # render, obs, grad image, bg read; mask+depth
    static = ns * 56 + C * npix * 28  # static layer, when the robot moved
    total = iters * per_iter + static
    fl = iters * dyn_pairs * (FWD_FLOPS + BWD_FLOPS) + static_pairs * FWD_FLOPS
    return {"bytes_per_tick": total, "floor_us": total / bw * 1e6,
            "flops_per_tick": fl, "flop_floor_us": fl / flops * 1e6}


def run(backend: str, device: str, args, path: str = "new") -> dict:
    """Time ``args.ticks`` online ticks on the refinement ``path``; returns phase statistics."""
    from realissim.protocol.messages import BodyPose, CameraFrame, ResetRequest
    from realissim.twind.correction import VisualCorrector
    from realissim.twind.physics.mujoco_backend import MujocoPhysics
    from realissim.twind.scene import quat_from_yaw
    from realissim.twind.twin import Twin
    from realissim.twind.views import SceneRenderer

    scene = scene_for(args.width, args.height, args.iterations)
    real = [c for c in scene.cameras if c.real]
    truth = MujocoPhysics(scene)
    lp, lq = truth.link_poses()
    imgs = SceneRenderer(scene, truth.model, truth.idx, real, device=device).render(lp[0], lq[0])
    twin = Twin(scene, backend=backend, device=device if backend == "mujoco-warp" else "cpu")
    twin.corrector = VisualCorrector(scene, twin.physics.model, twin.physics.idx, device=device,
                                     path=path)
    twin.apply_reset(ResetRequest({"tblock": BodyPose(np.array([0.565, 0.012, 0.0]),
                                                      quat_from_yaw(np.deg2rad(8)))}))
    phases: dict[str, list[float]] = {}
    total = []
    q0 = scene.robot.q_init.copy()
    redraws = 0
    for i in range(args.ticks + args.warmup):
        if args.move_robot:  # the arm sways, so the static layer is redrawn every tick
            q = q0.copy()
            q[0] += 0.2 * np.sin(2 * np.pi * 0.5 * i / scene.physics.rate)
            twin.state.traj.hold(0, q)
        now = time.time()
        for k, c in enumerate(real):
            twin.apply_frame(c.name, CameraFrame.from_image(imgs[k], i, now))
        tm: dict[str, float] = {}
        t0 = time.perf_counter()
        q_drawn = twin.corrector.estimator._static_q
        twin.tick(tm)
        dt = (time.perf_counter() - t0) * 1e3
        redraws += i >= args.warmup and twin.corrector.estimator._static_q is not q_drawn
        if i >= args.warmup:
            total.append(dt)
            for k, v in tm.items():
                phases.setdefault(k, []).append(v)
    corr = twin.corrector.estimator
    parts = breakdown(twin, real, imgs, args.ticks + args.warmup)
    fl = floor_model(len(corr.dyn_idx), len(corr.static_idx), corr.C, corr.npix,
                     args.iterations, args.bw, corr.r_dyn.tile_pairs(),
                     corr.r_static.tile_pairs(), args.flops)
    st = twin.physics.state()
    return {"backend": backend, "device": device, "path": corr.path.name, "ticks": args.ticks,
            "width": args.width, "height": args.height, "iterations": args.iterations,
            "move_robot": args.move_robot, "static_redraws": int(redraws),
            "tick_ms": float(np.mean(total)), "tick_p99_ms": float(np.percentile(total, 99)),
            "rate_hz": 1e3 / float(np.mean(total)),
            "phases_ms": {k: float(np.mean(v)) for k, v in phases.items()},
            "correct_parts_ms": parts,
            "gaussians_dynamic": len(corr.dyn_idx), "gaussians_static": len(corr.static_idx),
            "final_error_mm": float(np.linalg.norm(st.body_pos[0, 0, :2] - [0.55, 0.0]) * 1e3),
            "active_tiles": active_tiles(corr.r_dyn), "tiles": corr.r_dyn.ntiles, **fl}


def active_tiles(r) -> int:
    """Tiles the corrected bodies touched in the last forward (reads back)."""
    s, e = r.tile_start.numpy(), r.tile_end.numpy()
    return int((e > s).sum())


def breakdown(twin, real, imgs, seq0: int, n: int = 100) -> dict[str, float]:
    """Where the correct phase goes: frame upload, the device refinement, the host rest."""
    import warp as wp

    from realissim.protocol.messages import CameraFrame

    corrector = twin.corrector
    corr = corrector.estimator
    st = twin.physics.state()
    com, quat = corr.twin_pose(st.body_pos[0], st.body_quat[0])
    lp, lq = twin.physics.link_poses()
    out: dict[str, list[float]] = {"ingest": [], "refine_device": [], "hold_device": [],
                                   "state_read": [], "refine_static_device": []}
    for i in range(n):
        frames = {c.name: CameraFrame.from_image(imgs[k], seq0 + i, time.time())
                  for k, c in enumerate(real)}
        wp.synchronize_device(corr.device)
        t0 = time.perf_counter()
        w, _, _ = corrector._ingest(frames, float(st.time[0]), time.time())
        wp.synchronize_device(corr.device)
        t1 = time.perf_counter()
        corr._run_tick(w, com, quat, False, True)
        t2 = time.perf_counter()
        corr._run_tick(w, com, quat, False, False)
        t3 = time.perf_counter()
        twin.physics.state()
        twin.physics.link_poses()
        t4 = time.perf_counter()
        corr._stage_links(lp[0], lq[0])
        corr._run_tick(w, com, quat, False, True, static=True)
        t5 = time.perf_counter()
        for k, v in zip(out, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            out[k].append(v * 1e3)
    return {k: float(np.median(v)) for k, v in out.items()}


def main() -> None:
    """Command line entry."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backends", default="mujoco")
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=270)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--move-robot", action="store_true",
                    help="sway the arm so the static layer is redrawn every tick")
    ap.add_argument("--bw", type=float, default=3.35e12, help="memory bandwidth for the floor")
    ap.add_argument("--flops", type=float, default=67e12, help="fp32 FLOP/s for the floor")
    ap.add_argument("--paths", default="new",
                    help="refinement paths to time in turn, e.g. old,new (estimator.TickPath)")
    ap.add_argument("--out", default="bench/out/online.json")
    a = ap.parse_args()
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING if hasattr(wp, "LOG_WARNING") else 0
    res = [run(b, a.device, a, p) for b in a.backends.split(",") for p in a.paths.split(",")]
    print(f"{'backend':12s} {'path':9s} {'device':6s} {'size':>8s} {'it':>3s} {'tick ms':>8s} "
          f"{'Hz':>7s} {'floor us':>9s}  phases (mean ms)")
    for r in res:
        ph = " ".join(f"{k}={v:.3f}" for k, v in r["phases_ms"].items())
        print(f"{r['backend']:12s} {r['path']:9s} {r['device']:6s} "
              f"{r['width']:>4d}x{r['height']:<4d}"
              f"{r['iterations']:3d} {r['tick_ms']:8.2f} {r['rate_hz']:7.1f} "
              f"{r['floor_us']:9.1f}  {ph}  (err {r['final_error_mm']:.2f} mm)")
        print(f"  floor: {r['bytes_per_tick'] / 1e6:.1f} MB -> {r['floor_us']:.1f} us, "
              f"{r['flops_per_tick'] / 1e9:.2f} GFLOP -> {r['flop_floor_us']:.1f} us")
        print(f"  corrected bodies on {r['active_tiles']}/{r['tiles']} tiles; "
              f"static layer redrawn on {r['static_redraws']}/{r['ticks']} ticks; "
              "correct phase, median ms: " + " ".join(
            f"{k}={v:.3f}" for k, v in r["correct_parts_ms"].items()))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
