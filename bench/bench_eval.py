"""Offline evaluation speed and GPU-vs-CPU agreement (issue 11), most important part first.

    python bench/bench_eval.py --device cuda --out $OUT/eval.json        # the GPU machine
    python bench/bench_eval.py --device cpu --parts a --max-sim-s 2       # a CPU smoke run

Parts (``--parts abcd``), each on its own (a failure is recorded and the next runs), the
JSON rewritten after each so a call cut short still brings back what finished:

a. 60 episodes (20 shipped starts x 3) of ``--max-sim-s`` s of a small state policy
   (bench/data/eval-ckpt), mujoco-warp on the GPU vs the C engine (MuJoCo on all CPU
   cores), 60 worlds each: wall time, x real time, world-ticks/s, success rates.
b. GPU vs CPU agreement of those 60 episodes: how many end the same (ground-truth
   success, progress success, stuck), and the median end-pose difference.
c. world-ticks/s with the policy in the loop at N = 20, 256, 1024, 4096 worlds (one batch
   of N episodes of ``--scale-sim-s`` s), GPU memory in use; the C engine at N <= 1024.
d. a 20-checkpoint sweep (the shipped checkpoints cycled) x 60 episodes, all pairs sharing
   the worlds in one batch of 1200, on the GPU: the checkpoints stacked into one vmapped
   call per decision tick, then one by one (the baseline), and how many outcomes agree.
e. the wrist-camera policy (default image net, 96x96 renders of the wrist camera, one
   batched rasterizer call for all worlds per decision tick): world-ticks/s at N = 20, 256,
   1024 (``--wrist-worlds``), the C engine at N <= 256. Its weights are a few steps of
   training on synthetic data: the cost per tick is the same as a trained one's.

The policy runs on ``--device`` in both engines' runs, so (b) compares physics only.
World-ticks count the ticks of worlds whose episode is still running.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CKPTS = sorted((ROOT / "bench" / "data" / "eval-ckpt").glob("ckpt-*.pt"))


def gpu_mem_mib() -> float | None:
    """Device-wide memory in use (torch's view of the whole card: warp and torch both)."""
    try:
        import torch

        if not torch.cuda.is_available():
            return None
        free, total = torch.cuda.mem_get_info()
        return (total - free) / 2**20
    except Exception:  # noqa: BLE001 - a bench reports what it can
        return None


class Bench:
    def __init__(self, args):
        from realissim.twind.core import build
        from realissim.twind.eval_cli import load_starts
        from realissim.twind.scene import load_scene

        self.args = args
        self.scene = load_scene("pusht")
        self.starts = load_starts("pusht")
        engines = args.engines.split(",")
        self.models = {"mujoco": build(self.scene)} if "mujoco" in engines else {}
        if args.device.startswith("cuda") and "mujoco-warp" in engines:
            self.models["mujoco-warp"] = build(self.scene, "mujoco-warp", args.device)
        self.doc = {"host": platform.node(), "cpus": os.cpu_count(), "device": args.device,
                    "checkpoints": [p.name for p in CKPTS], "parts": {}}
        try:
            import torch

            if torch.cuda.is_available():
                self.doc["gpu"] = torch.cuda.get_device_name()
            torch.set_num_threads(min(8, os.cpu_count() or 1))
        except Exception:  # noqa: BLE001
            pass

    def save(self) -> None:
        out = Path(self.args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(self.doc, indent=2, default=_plain))

    def policy(self, model, ckpt):
        from realissim.policy.cfm import load_checkpoint_policy

        return load_checkpoint_policy(ckpt, device=self.args.device, scene_hash=self.scene.hash,
                                      body_names=model.body_names, tick_dt=model.dt,
                                      cuda_graphs=not self.args.no_cuda_graphs)

    def engines(self):
        return [b for b in ("mujoco-warp", "mujoco") if b in self.models]

    def run(self, backend, ckpts, episodes, nworld, max_sim_s, stack=True):
        from realissim.twind.evaluate import EvalConfig, evaluate_sweep

        model = self.models[backend]
        pols = [self.policy(model, c) for c in ckpts]
        mem0 = gpu_mem_mib()
        t0 = time.perf_counter()
        # only when asked: a baseline tree's EvalConfig may predate these fields
        late = {"latency_s": self.args.latency_ms / 1e3} if self.args.latency_ms else {}
        if self.args.no_overlap:
            late["overlap"] = False
        if self.args.no_pipeline:
            late["pipeline"] = False
        cfg = EvalConfig(max_sim_s=max_sim_s, **late)
        res = evaluate_sweep(model, pols, episodes, nworld, cfg, stack=stack)
        wall = time.perf_counter() - t0
        ticks = sum(r.world_ticks for r in res)
        sim = sum(r.sim_s for r in res)
        return res, {"backend": backend, "worlds": nworld, "episodes": len(episodes) * len(ckpts),
                     "wall_s": wall, "sim_s": sim, "x_realtime": sim / wall,
                     "world_ticks": ticks, "world_ticks_per_s": ticks / wall,
                     "gpu_mib_before": mem0, "gpu_mib_after": gpu_mem_mib()}

    def warm_up(self) -> None:
        """Compile/capture once per engine (warp kernels, CUDA graphs, torch) untimed."""
        from realissim.twind.evaluate import episodes_for

        for be in self.engines():
            self.run(be, CKPTS[-1:], episodes_for(self.starts[:2], 1), 2, 0.6)

    # ------------------------------------------------------------------ parts
    def part_a(self) -> dict:
        from realissim.twind.evaluate import episodes_for
        from realissim.twind.physics.mujoco_backend import MujocoPhysics

        eps = episodes_for(self.starts, 3, seed=0)
        out, self.outcomes = {}, {}
        per_thread = MujocoPhysics.WORLDS_PER_THREAD
        for be in self.engines():
            # the C engine once per --cpu-threads count (its pool splits the worlds)
            counts = self.args.cpu_threads if be == "mujoco" and self.args.cpu_threads else [0]
            for t in counts:
                if t:
                    MujocoPhysics.WORLDS_PER_THREAD = max(1, len(eps) // t)
                try:
                    res, row = self.run(be, CKPTS[-1:], eps, len(eps), self.args.max_sim_s)
                finally:
                    MujocoPhysics.WORLDS_PER_THREAD = per_thread
                s = res[0].summary()
                row.update(success=s["success"], progress_success=s["progress_success"])
                name = f"{be}/{t}threads" if t else be
                out[name] = row
                if be not in self.outcomes:
                    self.outcomes[be] = res[0].outcomes
                self.doc["parts"]["a"] = out
                self.save()
                print(f"a {name:16s} 60 episodes: {row['wall_s']:.2f} s wall, "
                      f"{row['x_realtime']:.0f}x real time, success {s['success']['k']}/60, "
                      f"progress {s['progress_success']['k']}/60", flush=True)
        return out

    def part_b(self) -> dict:
        if len(getattr(self, "outcomes", {})) < 2:
            raise RuntimeError("needs part a on both engines")
        g, c = self.outcomes["mujoco-warp"], self.outcomes["mujoco"]
        keys = ("success", "progress_success", "stuck")
        same = [all(getattr(a, k) == getattr(b, k) for k in keys) for a, b in zip(g, c)]
        out = {"episodes": len(g), "agree_all": int(sum(same)),
               **{f"agree_{k}": int(sum(getattr(a, k) == getattr(b, k) for a, b in zip(g, c)))
                  for k in keys},
               "median_abs_pos_err_diff_m": float(np.median([abs(a.pos_err - b.pos_err)
                                                            for a, b in zip(g, c)])),
               "disagree": [{"start": a.start, "repeat": a.repeat,
                             "gpu": {k: getattr(a, k) for k in keys},
                             "cpu": {k: getattr(b, k) for k in keys}}
                            for a, b, s in zip(g, c, same) if not s]}
        print(f"b GPU vs CPU: {out['agree_all']}/{out['episodes']} episodes end the same "
              f"(success {out['agree_success']}, progress {out['agree_progress_success']})",
              flush=True)
        return out

    def scale_rows(self, part: str, ckpt: Path, worlds: list[int], cpu_max: int,
                   seed: int) -> list[dict]:
        """One batch of N episodes per N and engine (the C engine up to ``cpu_max``)."""
        from realissim.twind.evaluate import episodes_for

        out = []
        self.doc["parts"][part] = out
        for n in worlds:
            reps = -(-n // len(self.starts))
            eps = episodes_for(self.starts, reps, seed=seed)[:n]
            for be in self.engines():
                if be == "mujoco" and n > cpu_max:
                    continue
                try:
                    _, row = self.run(be, [ckpt], eps, n, self.args.scale_sim_s)
                except Exception as e:  # noqa: BLE001 - e.g. out of memory at one size
                    row = {"backend": be, "worlds": n, "error": repr(e)}
                out.append(row)
                self.save()
                print(f"{part} {be:12s} N={n:5d}: " + (
                    f"{row['world_ticks_per_s'] / 1e3:8.1f} k world-ticks/s, "
                    f"{row['x_realtime']:7.0f}x real time, GPU {row['gpu_mib_after']} MiB"
                    if "error" not in row else row["error"]), flush=True)
        return out

    def part_c(self) -> list[dict]:
        return self.scale_rows("c", CKPTS[-1], self.args.worlds, self.args.cpu_max_worlds, 1000)

    def wrist_checkpoint(self) -> Path:
        """A wrist-camera checkpoint of the default image net for this scene (timing only)."""
        import dataclasses
        import tempfile

        from bench_policy import synthetic

        from realissim.policy.cfm import PolicyConfig, train

        cfg = PolicyConfig(repr="wrist")
        data = dataclasses.replace(synthetic(cfg, 256), scene_hash=self.scene.hash)
        out = Path(tempfile.mkdtemp(prefix="bench_eval_wrist_"))
        dev = self.args.device
        train(cfg, data, out, 5, 5, dev, progress=None)
        return sorted(out.glob("ckpt-*.pt"))[-1]

    def part_e(self) -> list[dict]:
        from realissim.twind.evaluate import episodes_for

        ckpt = self.wrist_checkpoint()
        for be in self.engines():  # warm-up: kernels, the batched renderer, torch
            self.run(be, [ckpt], episodes_for(self.starts[:2], 1), 2, 0.6)
        return self.scale_rows("e", ckpt, self.args.wrist_worlds, self.args.cpu_max_wrist, 2000)

    def part_d(self) -> dict:
        """The sweep with the checkpoints stacked into one call, then one by one (baseline)."""
        from realissim.twind.evaluate import episodes_for

        eps = episodes_for(self.starts, 3, seed=0)
        ckpts = [CKPTS[i % len(CKPTS)] for i in range(20)]
        be = self.engines()[0]
        rows = {}
        for how, stack in (("stacked", True), ("one_by_one", False)):
            res, row = self.run(be, ckpts, eps, len(ckpts) * len(eps), self.args.max_sim_s,
                                stack)
            row["per_checkpoint_success"] = [r.summary()["success"]["k"] for r in res]
            row["outcomes"] = [[o.success for o in r.outcomes] for r in res]
            rows[how] = row
            print(f"d {be:12s} sweep 20 x 60 episodes on {row['worlds']} worlds, {how}: "
                  f"{row['wall_s']:.1f} s wall, {row['world_ticks_per_s'] / 1e3:.1f} k "
                  "world-ticks/s", flush=True)
            self.doc["parts"]["d"] = rows
            self.save()
        same = sum(a == b for x, y in zip(rows["stacked"]["outcomes"],
                                          rows["one_by_one"]["outcomes"]) for a, b in zip(x, y))
        rows["same_outcomes"] = same
        rows["speedup"] = rows["one_by_one"]["wall_s"] / rows["stacked"]["wall_s"]
        print(f"d stacked vs one by one: {rows['speedup']:.2f}x, {same} of 1200 outcomes the "
              "same", flush=True)
        return rows


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--parts", default="abcde")
    p.add_argument("--max-sim-s", type=float, default=30.0, help="episode length of a, b, d")
    p.add_argument("--scale-sim-s", type=float, default=5.0, help="episode length of c")
    p.add_argument("--worlds", default="20,256,1024,4096")
    p.add_argument("--cpu-max-worlds", type=int, default=1024)
    p.add_argument("--wrist-worlds", default="20,256,1024")
    p.add_argument("--cpu-max-wrist", type=int, default=256)
    p.add_argument("--engines", default="mujoco-warp,mujoco",
                   help="which engines run (mujoco-warp needs a CUDA --device)")
    p.add_argument("--no-cuda-graphs", action="store_true",
                   help="sample the policy's flow eagerly (the baseline of its CUDA graphs)")
    p.add_argument("--latency-ms", type=float, default=0.0,
                   help="chunks start this long after their state (twind eval --latency-ms); "
                   "from one tick on, the policy decides while the device steps")
    p.add_argument("--no-overlap", action="store_true",
                   help="with --latency-ms: decide before stepping (the baseline)")
    p.add_argument("--no-pipeline", action="store_true",
                   help="the host reads each tick before launching the next (the baseline of "
                   "EvalConfig.pipeline)")
    p.add_argument("--cpu-threads", default="", metavar="T,T",
                   help="part a: run the C engine once per thread count (default: its own "
                   "choice, one thread per 4 worlds up to the cores)")
    p.add_argument("--out", default="bench/out/eval.json")
    a = p.parse_args()
    a.cpu_threads = [int(t) for t in a.cpu_threads.split(",") if t]
    a.worlds = [int(w) for w in a.worlds.split(",")]
    a.wrist_worlds = [int(w) for w in a.wrist_worlds.split(",")]
    if not CKPTS:
        print("no checkpoints in bench/data/eval-ckpt (bench/make_eval_checkpoints.py)",
              file=sys.stderr)
        return 2
    b = Bench(a)
    t0 = time.perf_counter()
    try:
        b.warm_up()
    except Exception:  # noqa: BLE001
        b.doc["warm_up_error"] = traceback.format_exc()
    b.doc["warm_up_s"] = time.perf_counter() - t0
    b.save()
    for part in a.parts:
        try:
            b.doc["parts"][part] = getattr(b, f"part_{part}")()
        except Exception:  # noqa: BLE001 - the next part still runs
            b.doc["parts"][part] = {"error": traceback.format_exc()}
            print(f"{part}: failed\n{traceback.format_exc()}", file=sys.stderr, flush=True)
        b.save()
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
