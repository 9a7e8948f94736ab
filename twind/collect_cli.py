"""``twind collect``: expert demonstrations recorded offline on N worlds (see ``collect``)."""

from __future__ import annotations

import argparse
import json
import logging
import sys

import numpy as np


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``collect`` subcommand."""
    c = sub.add_parser("collect", help="record expert demos offline on N worlds (no Zenoh)",
                       description="The scripted expert from seeded random starts in batches "
                       "of --envs worlds of the batched core; one MCAP recording per successful "
                       "episode in --record, as realissim-teleop --expert records them against "
                       "a twin (for realissim-train --demos or --virtual-demos).")
    c.add_argument("--scene", default="pusht.yaml", help="scene file or shipped name")
    c.add_argument("--episodes", type=int, default=None,
                   help="random starts (default 30), or how many saved states")
    c.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    c.add_argument("--envs", type=int, default=60, help="worlds stepped together (default 60)")
    c.add_argument("--aim", type=float, default=None,
                   help="the expert stops pushing at this fraction of the tolerances "
                   "(default: the expert's own, 0.6)")
    c.add_argument("--end-within", type=float, default=1.0, metavar="F",
                   help="an episode succeeds (and ends) once the block is within F x the "
                   "tolerances with the pusher clear for the settle time (default 1: the "
                   "1 cm / 5 deg of realissim-teleop --expert)")
    c.add_argument("--start-from", action="append", default=[], metavar="STATES",
                   help="demonstrate from the saved states of this file (twind eval "
                   "--save-failures; repeat for more) instead of random starts: the first "
                   "--episodes of them (default: all)")
    c.add_argument("--max-sim-s", type=float, default=60.0, help="episode limit (sim s)")
    c.add_argument("--keep-failed", action="store_true",
                   help="also write the episodes that did not succeed (marked failed)")
    c.add_argument("--prefix", default="collect", help="file names: PREFIX-sSEED.mcap")
    c.add_argument("--backend", choices=("mujoco", "mujoco-warp"), default="mujoco")
    c.add_argument("--device", default="cpu", help="warp device of mujoco-warp")
    c.add_argument("--record", required=True, metavar="DIR", help="folder of the recordings")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(fn=cmd_collect)
    return c


def cmd_collect(args) -> int:
    """``twind collect``: write the demos and print a one-line JSON summary."""
    from .collect import collect
    from .core import build
    from .scene import SceneError, load_scene

    if not args.verbose:  # one line per recording opened and closed is the daemon's log
        logging.getLogger("realissim.recording").setLevel(logging.WARNING)

    if (args.episodes is not None and args.episodes < 1) or args.envs < 1 \
            or args.max_sim_s <= 0:
        print("twind collect: --episodes and --envs must be >= 1, --max-sim-s > 0",
              file=sys.stderr)
        return 2
    try:
        model = build(load_scene(args.scene), args.backend, args.device)
        rows = None
        if args.start_from:
            from .core import load_state

            rows = np.concatenate([load_state(model, f, backend="mujoco").physics.get_exact()
                                   for f in args.start_from])
        n = args.episodes or (len(rows) if rows is not None else 30)
        rep = collect(model, args.record, n, args.seed, args.envs, args.aim,
                      args.end_within, args.max_sim_s, args.keep_failed, args.prefix,
                      progress=not args.no_progress, start_states=rows)
    except (SceneError, FileNotFoundError, ValueError) as e:
        print(f"twind collect: {e}", file=sys.stderr)
        return 2
    print(f"{rep.successes}/{rep.episodes} episodes succeeded; {len(rep.kept)} recordings in "
          f"{args.record} ({rep.wall_s:.1f} s wall, {rep.sim_s / max(rep.wall_s, 1e-9):.0f}x "
          "real time)", file=sys.stderr)
    print(json.dumps({"episodes": rep.episodes, "successes": rep.successes,
                      "recordings": len(rep.kept), "wall_s": rep.wall_s, "sim_s": rep.sim_s}))
    return 0
