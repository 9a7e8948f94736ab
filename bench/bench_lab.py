"""Lab benchmark: render time per camera image (OpenGL and mujoco-warp) and the 1 kHz physics.

    python bench/bench_lab.py --device cpu --sizes 96x54 --iters 5   # smoke: llvmpipe, warp CPU
    python bench/bench_lab.py --device cuda --renderers warp         # the GPU machine (no OpenGL)

Render: every real camera of the shipped lab, robot meshes, T-block, table texture,
with and without shadows, at each size. OpenGL: ms per image is ``mjv_updateScene`` +
``mjr_render`` + ``mjr_readPixels`` + the vertical flip. warp: frame upload, BVH refit,
trace and the copy back to host RGB, per camera call and for all cameras in one launch
(what the lab calls). Both are what the lab pays per frame, before encoding; an OpenGL
renderer that cannot start (no EGL) gives a row with its error. Physics: ms per 1 ms
physics step including the Python joint controller, robot holding still and while the
pusher sweeps the block. ``--device cpu``: Mesa's software EGL and warp's CPU device;
``cuda``: the default (NVIDIA) EGL and warp on CUDA.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MESA_EGL = "/usr/share/glvnd/egl_vendor.d/50_mesa.json"


def _select_device(device: str) -> None:
    # must happen before mujoco (and its EGL loader) is imported
    os.environ["MUJOCO_GL"] = "egl"
    os.environ["PYOPENGL_PLATFORM"] = "egl"
    if device == "cpu" and os.path.exists(MESA_EGL):
        os.environ["__EGL_VENDOR_LIBRARY_FILENAMES"] = MESA_EGL


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _timed(r, d, names, one_launch: bool, iters: int, warmup: int) -> dict:
    """ms per image over ``iters`` frames of every camera (after ``warmup`` frames)."""
    def frame():
        if one_launch:
            r.render_all(d)
        else:
            for n in names:
                r.render(d, n)

    for _ in range(warmup):
        frame()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        frame()
        ts.append((time.perf_counter() - t0) / len(names))
    ms = sorted(1e3 * t for t in ts)
    return {"ms_mean": sum(ms) / len(ms), "ms_p50": ms[len(ms) // 2],
            "ms_p99": ms[min(len(ms) - 1, int(0.99 * len(ms)))],
            "images_per_s": 1e3 * len(ms) / sum(ms)}


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return ""


def _gpu_name() -> str:
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                              capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def bench_render(sizes, iters: int, warmup: int, renderers, device: str, supersample: int
                 ) -> tuple[list[dict], str]:
    import mujoco

    from realissim.clients.lab.config import load_config
    from realissim.clients.lab.world import LabWorld

    rows, gl_renderer = [], ""
    for w, h in sizes:
        for shadows in (True, False):
            cfg = load_config().with_overrides(width=w, height=h, shadows=shadows)
            world = LabWorld(cfg)
            d = world.data
            mujoco.mj_forward(world.model, d)
            names = [c.name for c in cfg.cameras]
            base = {"case": "render", "size": f"{w}x{h}", "shadows": shadows,
                    "cameras": len(names)}
            if "opengl" in renderers:
                try:
                    from realissim.clients.lab.render import OpenGLRenderer

                    r = OpenGLRenderer(world.model, cfg.cameras)
                except Exception as e:  # the GPU machine has no OpenGL: say so, go on
                    rows.append({**base, "renderer": "opengl", "error": repr(e)[:200]})
                else:
                    with r:
                        if not gl_renderer:
                            from OpenGL import GL

                            r._ctx.make_current()
                            gl_renderer = GL.glGetString(GL.GL_RENDERER).decode()
                        t = _timed(r, d, names, False, iters, warmup)
                    rows.append({**base, "renderer": "opengl", "msaa": cfg.render.msaa,
                                 "call": "per camera", **t})
            if "warp" in renderers:
                from realissim.clients.lab.render_warp import WarpRenderer

                t0 = time.perf_counter()
                with WarpRenderer(world.model, cfg.cameras, device=device,
                                  samples_per_pixel=supersample) as r:
                    r.render_all(d)
                    first = time.perf_counter() - t0
                    t_one = _timed(r, d, names, False, iters, warmup)
                    t_all = _timed(r, d, names, True, iters, warmup)
                    wdev = r.device
                common = {**base, "renderer": "warp", "warp_device": wdev,
                          "supersample": supersample, "first_frame_s": first}
                rows.append({**common, "call": "per camera", **t_one})
                rows.append({**common, "call": "all cameras", **t_all})
    return rows, gl_renderer


def bench_physics(steps: int) -> list[dict]:
    import numpy as np

    from realissim.clients.lab.config import load_config
    from realissim.clients.lab.world import LabWorld

    rows = []
    world = LabWorld(load_config())
    world.step(50)
    t0 = time.perf_counter()
    world.step(steps)
    hold = (time.perf_counter() - t0) / steps
    rows.append({"case": "physics", "phase": "hold", "ms_per_step": 1e3 * hold,
                 "x_real_time": world.dt / hold})
    # sweep the pusher through the stem: small joint-space steps toward a pose that puts
    # the tip past the block (found with the lab's own Jacobian, not the twin's IK)
    import mujoco

    m, d = world.model, world.data
    q = world.target[0]
    jac = np.zeros((3, m.nv))
    qs = []
    for tip in np.linspace([0.55, -0.21, 0.013], [0.55, -0.08, 0.013], 60):
        for _ in range(30):
            d.qpos[:7] = q
            mujoco.mj_kinematics(m, d)
            p = world.tip_position()
            mujoco.mj_jac(m, d, jac, None, p, world.tool_body)
            J = jac[:, :7]
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), tip - p)
        qs.append(q.copy())
    world.reset()
    # approach first (not timed), then the timed sweep in contact
    for qk in np.linspace(world.target[0], qs[0], 40):
        world.set_target(qk)
        world.step(25)
    per = max(1, steps // len(qs))
    t0 = time.perf_counter()
    for qk in qs:
        world.set_target(qk)
        world.step(per)
    push = (time.perf_counter() - t0) / (per * len(qs))
    moved = float(world.block_pose()[0][1])
    rows.append({"case": "physics", "phase": "push", "ms_per_step": 1e3 * push,
                 "x_real_time": world.dt / push, "block_dy_m": moved})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                    help="cpu: Mesa software EGL; cuda: the default (GPU) EGL")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "lab.json"))
    ap.add_argument("--sizes", default="480x270,240x135,96x54")
    ap.add_argument("--iters", type=int, default=20, help="renders per camera per case")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3000,
                    help="physics steps per phase (0: no physics rows)")
    ap.add_argument("--renderers", default="opengl,warp", help="comma-separated: opengl,warp")
    ap.add_argument("--supersample", type=int, default=1,
                    help="warp samples per pixel per axis (2: 4 rays a pixel)")
    args = ap.parse_args(argv)
    try:
        sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
        if any(len(s) != 2 or min(s) < 8 for s in sizes):
            raise ValueError
    except ValueError:
        ap.error(f"--sizes must look like 480x270,96x54, got {args.sizes!r}")
    renderers = [r.strip() for r in args.renderers.split(",") if r.strip()]
    if not renderers or set(renderers) - {"opengl", "warp"}:
        ap.error(f"--renderers must name opengl and/or warp, got {args.renderers!r}")
    _select_device(args.device)

    render_rows, gl = bench_render(sizes, args.iters, args.warmup, renderers, args.device,
                                   args.supersample)
    phys_rows = bench_physics(args.steps) if args.steps > 0 else []
    print(f"lab render (OpenGL: {gl or 'not run'}), {args.iters} frames x 3 cameras per case")
    print(f"{'size':>9} {'shadows':>7} {'renderer':>10} {'call':>12} {'ms/img':>8} {'p99':>7} "
          f"{'img/s':>7}")
    for r in render_rows:
        head = f"{r['size']:>9} {str(r['shadows']):>7} {r['renderer']:>10}"
        if "error" in r:
            print(f"{head} unavailable: {r['error']}")
            continue
        print(f"{head} {r['call']:>12} {r['ms_mean']:8.2f} {r['ms_p99']:7.2f} "
              f"{r['images_per_s']:7.1f}")
    print(f"{'physics':>9} {'phase':>7} {'ms/step':>8} {'x rt':>7}")
    for r in phys_rows:
        print(f"{'':>9} {r['phase']:>7} {r['ms_per_step']:8.4f} {r['x_real_time']:7.1f}")
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "commit": _commit(),
            "device": args.device, "gl_renderer": gl, "host": platform.node(),
            "cpus": os.cpu_count(), "python": sys.version.split()[0],
            "mujoco": metadata.version("mujoco"), "renderers": renderers,
            "warp": _version("warp-lang"), "mujoco_warp": _version("mujoco-warp"),
            "gpu": _gpu_name()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": render_rows + phys_rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
