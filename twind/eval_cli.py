"""``twind eval``: offline evaluation of policies and checkpoint sweeps on N worlds."""

from __future__ import annotations

import argparse
import re
import sys
from importlib import resources
from pathlib import Path

import yaml

from realissim.policy.base import STOP_PROGRESS
from realissim.protocol.strict import yaml_error

STARTS_SUFFIX = ".starts"


def load_starts(spec: str) -> list[tuple[float, float, float]]:
    """Start poses (x, y, yaw rad) from a starts file, or a shipped one by scene name."""
    import math

    p = Path(spec)
    if not p.exists():
        name = spec.removesuffix(STARTS_SUFFIX).removesuffix(".yaml")
        shipped = resources.files("realissim.twind.scenes") / f"{name}{STARTS_SUFFIX}"
        if not shipped.is_file():
            raise FileNotFoundError(f"starts file {spec!r} not found (no file, no shipped "
                                    f"{name}{STARTS_SUFFIX})")
        text, where = shipped.read_text(), f"shipped {name}{STARTS_SUFFIX}"
    else:
        text, where = p.read_text(), str(p)
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ValueError(yaml_error(where, e)) from None
    rows = doc.get("starts") if isinstance(doc, dict) else None
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"{where}: needs a non-empty 'starts' list of [x, y, yaw_deg]")
    out = []
    for i, r in enumerate(rows):
        if not (isinstance(r, list) and len(r) == 3 and all(isinstance(v, int | float)
                                                            and not isinstance(v, bool)
                                                            for v in r)):
            raise ValueError(f"{where}: starts[{i}] must be [x, y, yaw_deg], got {r!r}")
        out.append((float(r[0]), float(r[1]), math.radians(float(r[2]))))
    return out


def make_policy(spec: str, model, device: str, period_s: float = 0.5,
                flow_steps: int | None = None, progress_noise: bool = False):
    """A policy from its command-line name: ``hold``, ``expert`` or a checkpoint path.

    ``period_s`` (replanning period) and ``flow_steps`` (Euler steps per chunk, None: the
    checkpoint's) apply to checkpoints, as the runner's ``--period`` and ``--flow-steps``;
    so does ``progress_noise`` (its ``--progress-noise``).
    """
    from .evaluate import HoldStill

    if spec == "hold":
        return HoldStill(), None
    if spec == "expert":
        from realissim.policy.batched import ExpertPolicy

        from .describe import describe_scene

        return ExpertPolicy(describe_scene(model.scene)), None
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"policy {spec!r}: not 'hold', 'expert' or a checkpoint file")
    from realissim.policy.cfm import load_checkpoint_policy

    pol = load_checkpoint_policy(path, device=device, scene_hash=model.scene.hash,
                                 body_names=model.body_names, tick_dt=model.dt,
                                 period_s=period_s, steps=flow_steps,
                                 progress_noise=progress_noise)
    step = getattr(pol, "step", None)
    if step is None:
        m = re.search(r"(\d+)", path.stem)
        step = int(m.group(1)) if m else None
    return pol, step


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``eval`` subcommand."""
    e = sub.add_parser("eval", help="evaluate policies offline on N worlds (no Zenoh)",
                       description="Run every policy on the same seeded episodes (starts x "
                       "repeats) in batches of --envs worlds; print a table and write "
                       "report.json and report.png (success vs training step for sweeps).")
    e.add_argument("--scene", default="pusht.yaml", help="scene file or shipped name")
    e.add_argument("--policy", "--checkpoint", dest="policies", action="append", default=[],
                   metavar="SPEC", help="'hold', 'expert' or a checkpoint; repeat for a sweep")
    e.add_argument("--starts", default="pusht", help="starts file (default: shipped pusht)")
    e.add_argument("--repeats", type=int, default=3, help="episodes per start (default 3)")
    e.add_argument("--envs", type=int, default=20,
                   help="worlds stepped together; a sweep's policies share them (default 20)")
    e.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    e.add_argument("--max-sim-s", type=float, default=30.0, help="episode length (sim s)")
    e.add_argument("--stop-progress", type=float, default=STOP_PROGRESS,
                   help="a world stops asking its policy once the policy's own progress "
                   "passes this (the runner's --stop-progress; default 0.9, the paper's)")
    e.add_argument("--stop-hold", type=float, default=0.0, metavar="S",
                   help="stop asking only once the progress has stayed above --stop-progress "
                   "for S s of sim time (the runner's --stop-hold; default 0: the first tick "
                   "above, the paper's)")
    e.add_argument("--score-at-stop", action="store_true",
                   help="end an episode only when the policy stops (or at --max-sim-s) and "
                   "score the pose then, as a deployed runner is scored (default: it also "
                   "ends, a success, once the block is held at the goal)")
    e.add_argument("--period", type=float, default=0.5,
                   help="a checkpoint's replanning period in s of sim time (the runner's "
                   "--period; default 0.5)")
    e.add_argument("--flow-steps", type=int, default=None,
                   help="Euler steps per chunk (the runner's --flow-steps; default: the "
                   "checkpoint's)")
    e.add_argument("--latency-ms", type=float, default=0.0,
                   help="start each chunk this long after the state it was computed from, "
                   "without the waypoints that fell due meanwhile, as the runner's chunks "
                   "reach the twin (its log says 'latency median'; default 0: at once)")
    e.add_argument("--progress-noise", action="store_true",
                   help="draw the progress channel's flow start from noise, as in training "
                   "(the runner's --progress-noise; default: from 0, so the stop does not "
                   "fire on a lucky draw)")
    e.add_argument("--backend", choices=("mujoco", "mujoco-warp"), default="mujoco")
    e.add_argument("--device", default="cpu", help="warp device of mujoco-warp / the policy")
    e.add_argument("--out", default="eval-out", help="report folder (default ./eval-out)")
    e.add_argument("--save-failures", metavar="FILE", default=None,
                   help="write the states where episodes got stuck (start states for "
                   "`twind serve --start-from`)")
    e.add_argument("--save-short", action="store_true",
                   help="with --save-failures: also the end states of episodes that stopped "
                   "on their own progress off the goal (demonstrations from there teach the "
                   "last centimetres)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.add_argument("--ray", action="store_true",
                   help="spread the policies over a Ray cluster, one worker per GPU (pip "
                   "install ray); without --ray-address a local cluster on 127.0.0.1")
    e.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="address of a running Ray cluster (e.g. 10.0.0.5:6379 or auto)")
    e.set_defaults(fn=cmd_eval)
    return e


def cmd_eval(args) -> int:
    """Run the evaluation described by ``args``."""
    from .core import build
    from .evaluate import EvalConfig, episodes_for, evaluate_sweep, save_failures
    from .report import Entry, table, write_report
    from .scene import SceneError, load_scene

    if args.repeats < 1 or args.envs < 1 or args.max_sim_s <= 0:
        print("twind eval: --repeats and --envs must be >= 1, --max-sim-s > 0", file=sys.stderr)
        return 2
    if args.save_short and not args.save_failures:
        print("twind eval: --save-short needs --save-failures FILE", file=sys.stderr)
        return 2
    if not 0 < args.stop_progress <= 1:
        print(f"twind eval: --stop-progress {args.stop_progress} must lie in (0, 1]",
              file=sys.stderr)
        return 2
    if args.period <= 0 or (args.flow_steps is not None and args.flow_steps < 1):
        print("twind eval: --period must be > 0 and --flow-steps >= 1", file=sys.stderr)
        return 2
    if not 0 <= args.stop_hold <= args.max_sim_s:
        print(f"twind eval: --stop-hold {args.stop_hold} must lie in [0, --max-sim-s]",
              file=sys.stderr)
        return 2
    if not 0 <= args.latency_ms < 1e3 * args.period:
        print(f"twind eval: --latency-ms {args.latency_ms} must lie in [0, the period "
              f"{1e3 * args.period:g} ms)", file=sys.stderr)
        return 2
    try:
        scene = load_scene(args.scene)
        starts = load_starts(args.starts)
    except (SceneError, FileNotFoundError, ValueError) as e:
        print(f"twind eval: {e}", file=sys.stderr)
        return 2
    episodes = episodes_for(starts, args.repeats, args.seed)
    cfg = EvalConfig(max_sim_s=args.max_sim_s, stop_progress=args.stop_progress,
                     stop_hold_s=args.stop_hold, score_at_stop=args.score_at_stop,
                     save_short=args.save_short, latency_s=args.latency_ms / 1e3)
    specs = args.policies or ["hold"]
    if args.ray or args.ray_address:
        from .eval_ray import INSTALL_HINT, available, evaluate_on_ray

        if not available():
            print(f"twind eval: {INSTALL_HINT}", file=sys.stderr)
            return 2
        try:
            done = evaluate_on_ray(args.scene, args.backend, args.device, specs, episodes,
                                   args.envs, cfg, args.ray_address, args.period,
                                   args.flow_steps, args.progress_noise,
                                   log=lambda m: print(m, file=sys.stderr))
        except (FileNotFoundError, ValueError, ImportError) as e:
            print(f"twind eval: {e}", file=sys.stderr)
            return 2
        entries = [Entry(spec, step, res) for spec, step, res in done]
        model = build(scene, "mujoco") if args.save_failures else None
    else:
        model = build(scene, args.backend, args.device)
        pols, steps = [], []
        for spec in specs:
            try:
                policy, step = make_policy(spec, model, args.device, args.period,
                                           args.flow_steps, args.progress_noise)
            except (FileNotFoundError, ValueError, ImportError) as e:
                print(f"twind eval: {e}", file=sys.stderr)
                return 2
            pols.append(policy)
            steps.append(step)
        print(f"evaluating {len(specs)} policies x {len(episodes)} episodes on {args.envs} "
              f"worlds ({args.backend})", file=sys.stderr)
        results = evaluate_sweep(model, pols, episodes, args.envs, cfg,
                                 progress=not args.no_progress and sys.stderr.isatty())
        entries = [Entry(spec, step, res) for spec, step, res in zip(specs, steps, results)]
    failures = max((e.result for e in entries), key=lambda r: len(r.failures), default=None)
    print(table(entries))
    paths = write_report(entries, args.out)
    print(f"wrote {paths['json']} and {paths['png']}")
    if args.save_failures and failures is not None:
        n = save_failures(model, failures, args.save_failures)
        kinds = [f.get("kind", "stuck") for f in failures.failure_info]
        print(f"saved {n} failure states ({kinds.count('stuck')} stuck, "
              f"{kinds.count('short')} short) to {args.save_failures}" if n else
              "no episode got stuck" + (" or stopped short" if args.save_short else "") +
              ": no failure states saved")
    return 0
