"""Host jitter probe: a periodic fixed workload in its own process, timed.

Issue 15's 240 Hz overruns stretch every phase of a tick at once. Run beside the daemon,
this probe (one thread, no GIL shared with anything) wakes every ``--period-ms`` and steps
the scene's MuJoCo model a fixed number of times (C code, about as long as the daemon's
physics phase). If its wake-ups come late or its workload stretches as often as the
daemon's ticks overrun, the stall is the host's (scheduling, steal time, memory
bandwidth), not the daemon's. Writes a JSON summary::

    python bench/host_jitter.py --seconds 30 --out bench/out/jitter.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def steal_jiffies() -> int | None:
    """Total steal time of all CPUs from /proc/stat (Linux; None elsewhere)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--period-ms", type=float, default=1000 / 240)
    p.add_argument("--steps", type=int, default=24, help="mj_step calls per period")
    p.add_argument("--out", default="bench/out/jitter.json")
    a = p.parse_args()

    import mujoco

    from realissim.twind.physics.model import build_model
    from realissim.twind.scene import load_scene

    m, _ = build_model(load_scene("pusht"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    period = a.period_ms / 1e3
    late, work = [], []
    steal0, t_end = steal_jiffies(), time.perf_counter() + a.seconds
    deadline = time.perf_counter() + period
    while deadline < t_end:
        while (now := time.perf_counter()) < deadline:
            time.sleep(min(deadline - now, 0.001) if deadline - now > 2e-4 else 0)
        late.append(now - deadline)
        t0 = time.perf_counter()
        mujoco.mj_step(m, d, a.steps)
        work.append(time.perf_counter() - t0)
        deadline += period
        if deadline < time.perf_counter():  # a missed period is counted, not caught up
            deadline = time.perf_counter() + period
    steal1 = steal_jiffies()
    late_ms, work_ms = 1e3 * np.array(late), 1e3 * np.array(work)
    med = float(np.median(work_ms))
    out = {"pid": os.getpid(), "periods": len(late), "period_ms": a.period_ms,
           "steps": a.steps, "cpus": os.cpu_count(),
           "late_ms": {q: float(np.percentile(late_ms, int(q[1:]))) for q in ("p50", "p99")}
           | {"max": float(late_ms.max())},
           "work_ms": {q: float(np.percentile(work_ms, int(q[1:]))) for q in ("p50", "p99")}
           | {"max": float(work_ms.max())},
           "late_over_1ms": int((late_ms > 1.0).sum()),
           "work_over_2x_median": int((work_ms > 2 * med).sum()),
           "steal_jiffies": None if steal0 is None or steal1 is None else steal1 - steal0}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"jitter: {out['periods']} periods, late p99 {out['late_ms']['p99']:.2f} ms "
          f"(>1 ms: {out['late_over_1ms']}), work p50/p99 {med:.2f}/"
          f"{out['work_ms']['p99']:.2f} ms (>2x: {out['work_over_2x_median']}), "
          f"steal {out['steal_jiffies']} jiffies", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
