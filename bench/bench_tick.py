"""Tick time per phase of the online twin, 1 world, through the real server tick.

Runs ``TwinServer.tick_once`` back to back (no sleeping) on a real Zenoh router
session bound to loopback, for each physics backend asked for, and reports the
mean / p50 / p99 of every phase and the ratio of each backend to the first.

    python bench/bench_tick.py --backends mujoco --ticks 600
    python bench/bench_tick.py --backends mujoco,mujoco-warp --device cuda --out bench/out/tick.json
"""

from __future__ import annotations

import argparse
import json
import platform
import socket
import subprocess
import time
from pathlib import Path

import numpy as np


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_backend(backend: str, device: str, ticks: int, scene_name: str) -> dict:
    """Time ``ticks`` ticks of one backend; returns per-phase statistics in ms."""
    from realissim.protocol.keys import Keys
    from realissim.protocol.session import open_session
    from realissim.twind.scene import load_scene
    from realissim.twind.server import TwinServer
    from realissim.twind.twin import Twin

    scene = load_scene(scene_name)
    dev = device if backend == "mujoco-warp" else "cpu"
    twin = Twin(scene, backend=backend, device=dev)
    session = open_session("router", listen=[f"tcp/127.0.0.1:{_port()}"])
    server = TwinServer(twin, session, Keys("bench"), scene.physics.rate, backend, dev)
    server.open()
    phases: dict[str, list[float]] = {}
    total = []
    try:
        for i in range(ticks + 20):
            t0 = time.perf_counter()
            server.tick_once()
            dt = (time.perf_counter() - t0) * 1e3
            if i >= 20:  # warm-up: JIT, graph capture, caches
                total.append(dt)
                for k, v in server.last_timing.items():
                    phases.setdefault(k, []).append(v)
    finally:
        server.close()
        session.close()

    def stats(x: list[float]) -> dict:
        a = np.asarray(x)
        return {"mean": float(a.mean()), "p50": float(np.median(a)),
                "p99": float(np.percentile(a, 99))}

    return {"backend": backend, "device": dev, "ticks": ticks, "tick_ms": stats(total),
            "phases_ms": {k: stats(v) for k, v in phases.items()},
            "max_rate_hz": 1e3 / float(np.mean(total))}


def card() -> str:
    """A one-line description of the machine."""
    gpu = ""
    try:
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    import os

    return f"{platform.processor() or platform.machine()} x{os.cpu_count()}" + (
        f", {gpu}" if gpu else ", no GPU")


def main() -> None:
    """Command line entry."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", default="mujoco")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--ticks", type=int, default=600)
    ap.add_argument("--scene", default="pusht")
    ap.add_argument("--out", default="bench/out/tick.json")
    a = ap.parse_args()
    results = [run_backend(b, a.device, a.ticks, a.scene) for b in a.backends.split(",")]
    base = results[0]["tick_ms"]["mean"]
    print(f"card: {card()}")
    print(f"{'backend':12s} {'device':6s} {'tick ms':>8s} {'p99':>7s} {'max Hz':>8s} {'ratio':>6s}"
          "  phases (mean ms)")
    for r in results:
        ph = " ".join(f"{k}={v['mean']:.3f}" for k, v in r["phases_ms"].items())
        print(f"{r['backend']:12s} {r['device']:6s} {r['tick_ms']['mean']:8.3f} "
              f"{r['tick_ms']['p99']:7.3f} {r['max_rate_hz']:8.0f} "
              f"{r['tick_ms']['mean'] / base:6.2f}  {ph}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"card": card(), "results": results}, indent=1))


if __name__ == "__main__":
    main()
