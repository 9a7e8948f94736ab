"""Where a batch tick of the offline engine goes (issue 11): kernels, launches, phases.

    python bench/profile_tick.py --device cuda --worlds 20,4096 --out $OUT/profile.json
    python bench/profile_tick.py --device cpu --worlds 4 --ticks 3        # a smoke run
    python bench/profile_tick.py --device cpu --worlds 20 --parts 4       # the solver's load
    python bench/profile_tick.py --device cuda --worlds 4096 --parts 5    # the host share, named

For each N, most important first:

1. graph replay of one tick (mujoco-warp, ``substeps`` steps): step only (ticks issued
   back to back, one sync at the end) and step + ``state()`` (the eval loop's pattern),
   ms per tick, on bench_physics's contact-rich push;
2. the same tick launched kernel by kernel under warp's CUDA activity timer: launches
   per tick and device time per kernel (summed over the tick), the top ``--top``. On the
   GPU the sum of kernel times against the replayed tick says whether the tick is
   launch-bound (sum << tick) or compute-bound (sum ~ tick). Eager launches add host
   gaps, so only the kernel sums and counts are read from this part;
3. the eval loop (``twind.evaluate``) with the small state policy of bench/data/eval-ckpt,
   one batch of N episodes of ``--sim-s`` s, its phases timed with a device sync at each
   end: physics step, state read-back, trajectory, policy. The syncs cost a little: the
   phase sum is compared with the same run untimed;
4. the solver's load per tick in part 1's replay and in part 3's eval loop: constraint rows
   per world (``data.nefc``) and solver iterations (``data.solver_niter``, the tick's last
   substep), mean and busiest world. The solver's loop runs until the slowest world
   converges, so the busiest world's iterations set a batch step's cost;
5. part 3's eval loop under cProfile (untimed, no syncs added): the functions with the most
   own time, so the host share at many worlds can be named (on the GPU a device wait shows
   as the read-back or copy that blocks). The sweep's setup (worlds built, graph captured) is
   in it once: warp's capture functions (``build_launch_info``) belong to it.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))


@contextlib.contextmanager
def _patched(cls, name: str, wrap):
    """``cls.name`` replaced by ``wrap(original)`` inside the block, restored after it."""
    orig = getattr(cls, name)
    setattr(cls, name, wrap(orig))
    try:
        yield orig
    finally:
        setattr(cls, name, orig)


def _sync(device: str) -> None:
    import warp as wp

    wp.init()  # a no-op once done; the C engine's run never started warp
    wp.synchronize_device(device)
    try:
        import torch

        if torch.cuda.is_available():
            torch.cuda.synchronize()
    except ImportError:
        pass


def replay(scene, n: int, targets: np.ndarray, device: str, ticks: int) -> dict:
    """ms per tick of the captured graph: step only, and step + state()."""
    from realissim.twind.physics.warp_backend import WarpPhysics

    ph = WarpPhysics(scene, n, device)
    q = targets[np.arange(len(targets))[:, None], np.arange(n)[None] % targets.shape[1]]
    for t in range(3):
        ph.step(q[t])
    ph.state()
    t0 = time.perf_counter()
    for t in range(ticks):
        ph.step(q[t % len(q)])
    _sync(device)
    step_ms = (time.perf_counter() - t0) * 1e3 / ticks
    t0 = time.perf_counter()
    for t in range(ticks):
        ph.step(q[t % len(q)])
        ph.state()
    both_ms = (time.perf_counter() - t0) * 1e3 / ticks
    return {"step_ms": step_ms, "step_state_ms": both_ms}


def kernels(scene, n: int, targets: np.ndarray, device: str, ticks: int, top: int) -> dict:
    """Launches and device time per kernel over ``ticks`` eagerly launched ticks."""
    import warp as wp
    import warp._src.context as ctx

    from realissim.twind.physics.warp_backend import WarpPhysics

    counts: collections.Counter = collections.Counter()

    def counting(orig):
        def launch(kernel, *a, **k):
            dim = k.get("dim", a[0] if a else 1)
            if int(np.prod(dim if isinstance(dim, tuple | list) else (dim,))) > 0:
                counts[getattr(kernel, "key", str(kernel))] += 1
            return orig(kernel, *a, **k)
        return launch

    # launch_tiled goes through launch: count launch only
    saved = ctx.launch, wp.launch
    ph = WarpPhysics(scene, n, device, graph=False)
    q = targets[np.arange(len(targets))[:, None], np.arange(n)[None] % targets.shape[1]]
    for t in range(3):
        ph.step(q[t])
    _sync(device)
    ctx.launch = wp.launch = counting(ctx.launch)
    timed = device.startswith("cuda")
    try:
        if timed:
            wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        for t in range(ticks):
            ph.step(q[(t + 3) % len(q)])
        _sync(device)
        results = wp.timing_end() if timed else []
    finally:
        ctx.launch, wp.launch = saved
    per: dict[str, float] = collections.defaultdict(float)
    for r in results:
        per[r.name] += r.elapsed / ticks
    total = sum(per.values())
    launches = sum(counts.values()) / ticks
    rows = sorted(per.items(), key=lambda kv: -kv[1])[:top]
    return {"launches_per_tick": launches, "distinct_kernels": len(counts),
            "kernel_ms_per_tick": total if timed else None,
            "top": [{"kernel": k, "ms_per_tick": v, "share": v / total if total else None,
                     "launches_per_tick": counts[k] / ticks if k in counts else None}
                    for k, v in rows],
            "top_by_count": counts.most_common(top) if not timed else None}


def _eval_setup(scene, n: int, device: str, backend: str = "mujoco-warp", warm: bool = True):
    """The eval loop's model, the small state policy and N episodes of the shipped starts
    (``warm``: one short sweep first, so kernels are compiled before anything is timed)."""
    from realissim.policy.cfm import load_checkpoint_policy
    from realissim.twind import evaluate as ev
    from realissim.twind.core import build
    from realissim.twind.eval_cli import load_starts

    model = build(scene, backend, device)
    ckpt = sorted((ROOT / "bench" / "data" / "eval-ckpt").glob("ckpt-*.pt"))[-1]
    pol = load_checkpoint_policy(ckpt, device="cuda" if device.startswith("cuda") else "cpu",
                                 scene_hash=scene.hash, body_names=model.body_names,
                                 tick_dt=model.dt)
    starts = load_starts("pusht")
    eps = ev.episodes_for(starts, -(-n // len(starts)))[:n]
    if warm:
        ev.evaluate_sweep(model, [pol], eps[: min(n, 4)], min(n, 4),
                          ev.EvalConfig(max_sim_s=0.6))
    return model, pol, eps


def eval_phases(scene, n: int, device: str, sim_s: float, backend: str = "mujoco-warp") -> dict:
    """The eval loop's phases (synced timers) and its untimed wall for the same batch
    (``backend`` mujoco: the C engine, whose host phases are the GPU loop's too)."""
    from realissim.twind import evaluate as ev
    from realissim.twind import trajectory
    from realissim.twind.physics import mujoco_backend, warp_backend

    physics = warp_backend.WarpPhysics if backend == "mujoco-warp" else mujoco_backend.MujocoPhysics
    model, pol, eps = _eval_setup(scene, n, device, backend)
    cfg = ev.EvalConfig(max_sim_s=sim_s)
    t0 = time.perf_counter()
    res = ev.evaluate_sweep(model, [pol], eps, n, cfg)
    untimed = time.perf_counter() - t0
    ticks = sum(r.world_ticks for r in res) / n

    spent: dict[str, float] = collections.defaultdict(float)
    calls: collections.Counter = collections.Counter()
    patches = [(physics, "__init__", "setup (worlds built, graph captured)"),
               (physics, "step", "physics step"),
               (physics, "state", "state read-back"),
               (physics, "get_exact", "exact state read-back"),
               (trajectory.TrajectoryBatch, "at", "trajectory"),
               (trajectory.TrajectoryBatch, "start_many", "trajectory"),
               (type(pol), "act_batch", "policy")]
    def timer(phase: str):
        def wrap(orig):
            def timed(*a, **k):
                _sync(device)
                t = time.perf_counter()
                out = orig(*a, **k)
                _sync(device)
                spent[phase] += time.perf_counter() - t
                calls[phase] += 1
                return out
            return timed
        return wrap

    with contextlib.ExitStack() as stack:
        for cls, name, phase in patches:
            if getattr(cls, name, None) is not None:
                stack.enter_context(_patched(cls, name, timer(phase)))
        t0 = time.perf_counter()
        ev.evaluate_sweep(model, [pol], eps, n, cfg)
        wall = time.perf_counter() - t0
    phases = {k: {"ms_per_tick": v * 1e3 / ticks, "calls": calls[k]} for k, v in spent.items()}
    rest = wall - sum(spent.values())
    phases["rest (the eval loop's own host work)"] = {"ms_per_tick": rest * 1e3 / ticks,
                                                      "calls": None}
    out = {"worlds": n, "backend": backend, "ticks": ticks, "untimed_wall_s": untimed,
           "untimed_ms_per_tick": untimed * 1e3 / ticks, "timed_wall_s": wall,
           "world_ticks_per_s": n * ticks / untimed, "phases": phases}
    if backend == "mujoco-warp" and device.startswith("cuda"):
        out["physics_gpu"] = physics_gpu_time(model, pol, eps, n, cfg, physics)
    return out


def _load(ph) -> tuple[np.ndarray, np.ndarray]:
    """Constraint rows and solver iterations of every world after the last step."""
    return (np.asarray(ph.data.nefc.numpy(), float).ravel(),
            np.asarray(ph.data.solver_niter.numpy(), float).ravel())


def _load_summary(rows: list) -> dict:
    rows_, iters = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    return {"ticks": len(rows), "rows_mean": float(rows_.mean()),
            "rows_busiest": float(rows_.max(axis=1).mean()),
            "iterations_mean": float(iters.mean()),
            "iterations_slowest": float(iters.max(axis=1).mean())}


def solver_load(scene, n: int, targets: np.ndarray, device: str, ticks: int,
                sim_s: float) -> dict:
    """Constraint rows and solver iterations per tick: part 1's replay vs part 3's eval loop."""
    from realissim.twind import evaluate as ev
    from realissim.twind.physics.warp_backend import WarpPhysics

    ph = WarpPhysics(scene, n, device)
    q = targets[np.arange(len(targets))[:, None], np.arange(n)[None] % targets.shape[1]]
    replayed = []
    for t in range(ticks + 3):  # the ticks part 1 times
        ph.step(q[t % len(q)])
        replayed.append(_load(ph))
    model, pol, eps = _eval_setup(scene, n, device, warm=False)
    looped = []

    def loading(orig):
        def step(self, *a, **k):
            orig(self, *a, **k)
            looped.append(_load(self))
        return step

    with _patched(WarpPhysics, "step", loading):
        ev.evaluate_sweep(model, [pol], eps, n, ev.EvalConfig(max_sim_s=sim_s))
    return {"replay": _load_summary(replayed), "eval": _load_summary(looped)}


def eval_cprofile(scene, n: int, device: str, sim_s: float, top: int) -> dict:
    """Part 3's eval loop under cProfile: the ``top`` functions by own time, ms per tick."""
    import cProfile
    import pstats

    from realissim.twind import evaluate as ev

    model, pol, eps = _eval_setup(scene, n, device)
    prof = cProfile.Profile()
    prof.enable()
    res = ev.evaluate_sweep(model, [pol], eps, n, ev.EvalConfig(max_sim_s=sim_s))
    prof.disable()
    ticks = sum(r.world_ticks for r in res) / n
    stats = pstats.Stats(prof).stats
    rows = sorted(stats.items(), key=lambda kv: -kv[1][2])[:top]
    return {"ticks": ticks, "top_own_time": [
        {"function": f"{Path(f).name}:{line}({name})", "calls": nc,
         "own_ms_per_tick": tt * 1e3 / ticks, "cum_ms_per_tick": ct * 1e3 / ticks}
        for (f, line, name), (_, nc, tt, ct, _) in rows]}


def physics_gpu_time(model, pol, eps, n: int, cfg, physics) -> dict:
    """The device time of each physics step inside the eval loop, between CUDA events on the
    stream (no host sync added): against the replay's step it says whether the loop's physics
    phase is heavier work or host-side waiting."""
    import warp as wp

    from realissim.twind import evaluate as ev

    pairs: list[tuple] = []

    def timing(orig):
        def step(self, *a, **k):
            stream = wp.get_stream(self.device)
            e0, e1 = wp.Event(self.device, enable_timing=True), wp.Event(self.device,
                                                                          enable_timing=True)
            stream.record_event(e0)
            orig(self, *a, **k)
            stream.record_event(e1)
            pairs.append((e0, e1))
        return step

    with _patched(physics, "step", timing):
        t0 = time.perf_counter()
        ev.evaluate_sweep(model, [pol], eps, n, cfg)
        wall = time.perf_counter() - t0
    wp.synchronize()
    ms = np.array([wp.get_event_elapsed_time(a, b) for a, b in pairs])
    return {"steps": len(ms), "gpu_ms_per_step_p50": float(np.median(ms)),
            "gpu_ms_per_step_mean": float(ms.mean()), "gpu_ms_per_step_p95":
            float(np.percentile(ms, 95)), "wall_ms_per_step": wall * 1e3 / max(1, len(ms))}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--worlds", default="20,4096")
    p.add_argument("--ticks", type=int, default=20)
    p.add_argument("--sim-s", type=float, default=3.0)
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--parts", default="12345")
    p.add_argument("--eval-backend", default="mujoco-warp", choices=("mujoco-warp", "mujoco"),
                   help="part 3's engine (mujoco: the C engine, for the host phases on a CPU)")
    p.add_argument("--out", default="bench/out/profile.json")
    a = p.parse_args(argv)

    from bench_physics import push_targets

    from realissim.twind.scene import load_scene

    scene = load_scene("pusht")
    targets = push_targets(scene, max(a.ticks + 6, 60))
    doc: dict = {"host": platform.node(), "device": a.device, "scene_hash": scene.hash,
                 "worlds": {}}
    try:
        import torch

        if torch.cuda.is_available():
            doc["gpu"] = torch.cuda.get_device_name()
    except ImportError:
        pass
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for n in [int(x) for x in a.worlds.split(",")]:
        row = doc["worlds"][str(n)] = {}
        parts = {"1": (replay, (scene, n, targets, a.device, a.ticks)),
                 "2": (kernels, (scene, n, targets, a.device, a.ticks, a.top)),
                 "3": (eval_phases, (scene, n, a.device, a.sim_s, a.eval_backend)),
                 "4": (solver_load, (scene, n, targets, a.device, a.ticks, a.sim_s)),
                 "5": (eval_cprofile, (scene, n, a.device, a.sim_s, a.top))}
        for part, (fn, args) in parts.items():
            if part not in a.parts:
                continue
            t0 = time.perf_counter()
            try:
                row[part] = fn(*args)
            except Exception as e:  # noqa: BLE001 - a profile records what failed, goes on
                row[part] = {"error": f"{type(e).__name__}: {e}"}
            print(f"N={n} part {part} ({time.perf_counter() - t0:.0f} s):",
                  json.dumps(row[part], default=float)[:1500], flush=True)
            out.write_text(json.dumps(doc, indent=2, default=float))
    return doc


if __name__ == "__main__":
    main()
