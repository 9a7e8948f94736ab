"""Physics throughput: mujoco-warp (N worlds, graph replay) vs MuJoCo's mujoco.rollout on all cores.

Every world runs the PushT scene through a contact-rich push (the pusher is lowered
in front of the T's stem and sweeps through it, 16 push lines spread over worlds),
with a per-tick joint target and a per-tick (zero) wrench on the block, one tick =
``substeps`` physics steps. Both engines get the same targets from one invocation,
so their ratio is measured on one machine.

* tick (mujoco-warp): ``step(q_des, wrench)`` + ``state()`` (inputs up, packed state
  down, synchronised); step-only: ticks issued back to back, one sync at the end.
* tick (rollout): one ``mujoco.rollout`` call of ``substeps`` steps for all N worlds
  on a persistent pool of ``--threads`` threads (ctrl + xfrc as its controls); the
  solver warm start does not carry across rollout calls.
* ticks/s = 1000 / ms per tick; x real time = ticks/s x N / rate (simulated seconds
  per wall second, summed over worlds).

    python bench/bench_physics.py --device cuda --worlds 1,256,1024,4096 --ticks 200
    python bench/bench_physics.py --device cpu --worlds 1,4 --ticks 20
"""

from __future__ import annotations

import argparse
import datetime
import gc
import json
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path

import numpy as np

NVAR = 16  # distinct push lines; world w follows line w % NVAR


# The GPU machine has no Pinocchio: the targets of the shipped scene come precomputed.
TARGETS_FILE = Path(__file__).parent / "data" / "push_targets.npz"


def push_targets(scene, ticks: int) -> np.ndarray:
    """Joint targets (ticks, NVAR, 7): lower the pusher before the stem, then sweep +y."""
    try:
        from realissim.policy.kinematics import PandaKinematics

        kin = PandaKinematics.from_scene(scene)
    except ImportError:  # no Pinocchio, or no example-robot-data for its Panda
        with np.load(TARGETS_FILE) as f:
            if str(f["scene_hash"]) != scene.hash or len(f["q"]) < ticks:
                raise RuntimeError(f"{TARGETS_FILE} is for another scene or fewer ticks; "
                                   "compute them where Pinocchio is installed") from None
            return f["q"][:ticks].copy()

    rate = scene.physics.rate
    out = np.zeros((ticks, NVAR, 7))
    for v, x in enumerate(np.linspace(0.53, 0.59, NVAR)):
        q = scene.robot.q_init.copy()
        # 0.3 s to a point above the start, 0.2 s down to 1.2 cm, then 0.12 m/s along +y
        keys = [(0.0, kin.tip(q)), (0.3, [x, -0.20, 0.06]), (0.5, [x, -0.20, 0.012]),
                (3.0, [x, 0.10, 0.012])]
        ts = np.array([k[0] for k in keys])
        ps = np.array([k[1] for k in keys], dtype=np.float64)
        for i in range(ticks):
            t = (i + 1) / rate
            p = np.array([np.interp(t, ts, ps[:, c]) for c in range(3)])
            q, _ = kin.solve(p, q)
            out[i, v] = q
    return out


def write_targets(scene, ticks: int = 400) -> None:
    """Precompute the targets for machines without Pinocchio (``--write-targets``)."""
    np.savez_compressed(TARGETS_FILE, q=push_targets(scene, ticks), scene_hash=scene.hash)


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"mean": float(a.mean()), "p50": float(np.median(a)), "p99": float(np.percentile(a, 99))}


def _gpu_process_mib() -> float | None:
    """This process's GPU memory as nvidia-smi reports it (includes the CUDA context)."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-compute-apps=pid,used_memory",
                              "--format=csv,noheader,nounits"], capture_output=True, text=True,
                             timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in out.splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) == 2 and parts[0] == str(os.getpid()):
            return float(parts[1])
    return None


def bench_warp(scene, n: int, targets: np.ndarray, device: str, warmup: int) -> dict:
    """Time mujoco-warp with ``n`` worlds; memory from warp's device counters."""
    import warp as wp

    from realissim.twind.physics.warp_backend import BUFFER_OVERFLOWS, WarpPhysics

    dev = wp.get_device(device)
    gc.collect()
    wp.synchronize_device(dev)
    free0 = dev.free_memory if dev.is_cuda else None
    pool0 = (wp.get_mempool_used_mem_current(dev) if dev.is_cuda and wp.is_mempool_enabled(dev)
             else None)
    t0 = time.perf_counter()
    p = WarpPhysics(scene, n, device=device)
    setup_s = time.perf_counter() - t0
    ticks = targets.shape[0]
    sel = np.arange(n) % NVAR
    qs = [np.ascontiguousarray(targets[i, sel]) for i in range(ticks)]
    wrench = np.zeros((n, p.nbody, 6))
    for i in range(warmup):
        p.step(qs[i % ticks], wrench)
        p.state()
    for w in range(n):
        p.reset(w)
    tick_ms = []
    for i in range(ticks):
        t = time.perf_counter()
        p.step(qs[i], wrench)
        p.state()
        tick_ms.append((time.perf_counter() - t) * 1e3)
    final = p.state()
    for w in range(n):
        p.reset(w)
    t = time.perf_counter()
    for i in range(ticks):
        p.step(qs[i], wrench)
    wp.synchronize_device(dev)
    step_only_ms = (time.perf_counter() - t) * 1e3 / ticks
    nacon = int(p.data.nacon.numpy()[0])
    ovf = int(np.bitwise_or.reduce(p.overflow()))
    res = {"engine": "mujoco-warp", "device": str(dev), "nworld": n, "ticks": ticks,
           "setup_s": setup_s, "tick_ms": _stats(tick_ms), "step_only_ms": step_only_ms,
           "nconmax_per_world": p.nconmax, "njmax_per_world": p.njmax,
           "contacts_last_tick": nacon, "overflow_bits": ovf,
           "buffer_overflow": bool(ovf & BUFFER_OVERFLOWS),
           "block_travel_m": float(np.linalg.norm(final.body_pos[:, 0, :2]
                                                  - scene.bodies[0].init.pos[:2], axis=1).mean()),
           "finite": bool(np.isfinite(final.body_pos).all())}
    if dev.is_cuda:
        wp.synchronize_device(dev)
        res["gpu_mib_free_drop"] = (free0 - dev.free_memory) / 2**20
        if pool0 is not None:
            res["gpu_mib_mempool"] = (wp.get_mempool_used_mem_current(dev) - pool0) / 2**20
        res["gpu_mib_process_nvidia_smi"] = _gpu_process_mib()
    del p
    gc.collect()
    return res


def bench_core(scene, n: int, targets: np.ndarray, device: str, warmup: int) -> dict | None:
    """Time the twin core's ``step(model, state, control)`` + ``observe()`` on mujoco-warp."""
    try:
        from realissim.twind.core import Control, build, make_state, step
    except ImportError:  # a checkout from before the batched core
        return None
    model = build(scene, "mujoco-warp", device)
    t0 = time.perf_counter()
    st = make_state(model, n)
    setup_s = time.perf_counter() - t0
    ticks = targets.shape[0]
    sel = np.arange(n) % NVAR
    qs = [np.ascontiguousarray(targets[i, sel]) for i in range(ticks)]
    wrench = np.zeros((n, model.nbody, 6))
    for i in range(warmup):
        step(model, st, Control(q_des=qs[i % ticks], wrench=wrench))
        st.observe()
    tick_ms = []
    for i in range(ticks):
        t = time.perf_counter()
        step(model, st, Control(q_des=qs[i], wrench=wrench))
        st.observe()
        tick_ms.append((time.perf_counter() - t) * 1e3)
    final = st.observe()
    return {"engine": "core (mujoco-warp)", "device": str(st.physics.device), "nworld": n,
            "ticks": ticks, "setup_s": setup_s, "tick_ms": _stats(tick_ms),
            "finite": bool(np.isfinite(final.body_pos).all())}


def bench_rollout(scene, n: int, targets: np.ndarray, threads: int) -> dict:
    """Time mujoco.rollout: one call of ``substeps`` steps per tick for all ``n`` worlds."""
    import mujoco
    from mujoco import rollout

    from realissim.twind.physics.model import build_model

    m, idx = build_model(scene)
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)
    d.qpos[idx.arm_qpos] = scene.robot.q_init
    d.ctrl[:] = scene.robot.q_init
    for b, adr in zip(scene.bodies, idx.body_qpos):
        d.qpos[adr : adr + 3] = b.init.pos
        d.qpos[adr + 3 : adr + 7] = b.init.quat
    mujoco.mj_forward(m, d)
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    spec = mujoco.mjtState.mjSTATE_CTRL.value | mujoco.mjtState.mjSTATE_XFRC_APPLIED.value
    s0 = np.zeros(mujoco.mj_stateSize(m, full))
    mujoco.mj_getState(m, d, s0, full)
    nctl = mujoco.mj_stateSize(m, spec)
    sub = scene.physics.substeps
    state = np.tile(s0, (n, 1))
    out = np.zeros((n, sub, s0.size))
    control = np.zeros((n, sub, nctl))  # ctrl (nu) then xfrc_applied (nbody x 6), all zero
    sel = np.arange(n) % NVAR
    datas = [mujoco.MjData(m) for _ in range(max(threads, 1))]
    tick_ms = []
    qadr = 1 + idx.body_qpos[0]  # state layout: time, qpos, qvel, ...
    with rollout.Rollout(nthread=threads) as r:
        for i in range(targets.shape[0]):
            t = time.perf_counter()
            control[:, :, : m.nu] = targets[i, sel][:, None, :]
            r.rollout(m, datas, state, control, control_spec=spec, state=out)
            state = out[:, -1].copy()
            tick_ms.append((time.perf_counter() - t) * 1e3)
    travel = np.linalg.norm(state[:, qadr : qadr + 2] - scene.bodies[0].init.pos[:2], axis=1)
    return {"engine": "mujoco.rollout", "device": f"cpu x{threads} threads", "nworld": n,
            "ticks": targets.shape[0], "tick_ms": _stats(tick_ms),
            "block_travel_m": float(travel.mean()), "finite": bool(np.isfinite(state).all())}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _card(device: str) -> str:
    gpu = ""
    if device != "cpu":
        try:
            gpu = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            gpu = ""
    cpu = f"{platform.processor() or platform.machine()} x{os.cpu_count()}"
    return cpu + (f", {gpu.splitlines()[0]}" if gpu else "")


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, print a table and write the JSON results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", help="warp device: cuda, cuda:N or cpu")
    ap.add_argument("--worlds", default="1,256,1024,4096", help="comma-separated world counts")
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                    help="mujoco.rollout threads (default: all cores)")
    ap.add_argument("--scene", default="pusht.yaml")
    ap.add_argument("--no-rollout", action="store_true", help="skip the MuJoCo CPU baseline")
    ap.add_argument("--out", default=None, help="JSON path (default bench/out/physics-<dev>.json)")
    ap.add_argument("--write-targets", action="store_true",
                    help=f"only precompute the push targets into {TARGETS_FILE.name} (for a "
                    "machine without Pinocchio) and exit")
    a = ap.parse_args(argv)
    if a.write_targets:
        from realissim.twind.scene import load_scene

        write_targets(load_scene(a.scene))
        print(f"wrote {TARGETS_FILE}")
        return 0
    try:
        worlds = [int(w) for w in a.worlds.split(",") if w.strip()]
    except ValueError:
        ap.error(f"--worlds: expected comma-separated integers, got {a.worlds!r}")
    if not worlds or min(worlds) < 1 or a.ticks < 1 or a.warmup < 0 or a.threads < 0:
        ap.error("--worlds must be positive integers, --ticks >= 1, --warmup/--threads >= 0")

    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING  # no per-module load lines
    wp.init()
    try:
        wp.get_device(a.device)
    except (RuntimeError, ValueError) as e:
        ap.error(f"--device {a.device!r}: {e}")
    from realissim.twind.scene import load_scene

    scene = load_scene(a.scene)
    rate = scene.physics.rate
    targets = push_targets(scene, a.ticks)
    rows = []
    for n in worlds:
        r = bench_warp(scene, n, targets, a.device, a.warmup)
        rows.append(r)
        c = bench_core(scene, n, targets, a.device, a.warmup)
        if c is not None:
            rows.append(c)
        if not a.no_rollout:
            rows.append(bench_rollout(scene, n, targets, a.threads))
    for r in rows:
        r["ticks_per_s"] = 1e3 / r["tick_ms"]["mean"]
        r["x_realtime"] = r["ticks_per_s"] * r["nworld"] / rate
    for n in worlds:
        w = [r for r in rows if r["nworld"] == n]
        cpu = [r for r in w if r["engine"] == "mujoco.rollout"]
        for r in w:
            if cpu and r is not cpu[0]:
                r["speedup_vs_rollout"] = cpu[0]["tick_ms"]["mean"] / r["tick_ms"]["mean"]

    print(f"\nphysics: {scene.name}, {scene.physics.substeps} substeps per 1/{rate:g} s tick, "
          f"{a.ticks} ticks, {_card(a.device)}")
    hdr = (f"{'engine':<20}{'device':<18}{'N':>6}{'ms/tick':>10}{'p99':>9}{'step-only':>11}"
           f"{'ticks/s':>10}{'x real':>10}{'vs CPU':>8}{'GPU MiB':>9}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        so = f"{r['step_only_ms']:.2f}" if "step_only_ms" in r else "-"
        sp = f"{r['speedup_vs_rollout']:.2f}" if "speedup_vs_rollout" in r else "-"
        mem = r.get("gpu_mib_free_drop")
        print(f"{r['engine']:<20}{r['device'][:17]:<18}{r['nworld']:>6}"
              f"{r['tick_ms']['mean']:>10.2f}{r['tick_ms']['p99']:>9.2f}{so:>11}"
              f"{r['ticks_per_s']:>10.1f}{r['x_realtime']:>10.1f}{sp:>8}"
              f"{(f'{mem:.0f}' if mem is not None else '-'):>9}")
    bad = [r for r in rows if r.get("buffer_overflow") or not r["finite"]]
    for r in bad:
        print(f"WARNING: {r['engine']} N={r['nworld']}: overflow bits {r.get('overflow_bits')}, "
              f"finite={r['finite']}")
    result = {"bench": "physics", "date": datetime.datetime.now().isoformat(timespec="seconds"),
              "commit": _commit(), "card": _card(a.device), "scene": scene.name,
              "substeps": scene.physics.substeps, "rate": rate, "ticks": a.ticks,
              "threads": a.threads,
              "definitions": {"ticks_per_s": "1000 / mean ms per tick (all N worlds advance)",
                              "x_realtime": "ticks_per_s * nworld / rate"},
              "versions": {k: metadata.version(k) for k in ("mujoco", "mujoco-warp",
                                                             "warp-lang")},
              "results": rows}
    out = Path(a.out) if a.out else (Path(__file__).parent / "out"
                                     / f"physics-{a.device.replace(':', '')}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
