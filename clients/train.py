"""``realissim-train``: train a flow-matching policy on recorded twin demonstrations.

    realissim-train --demos DIR --repr state --out RUN/ [--steps 20000] [--ckpt-every 1000]

Reads every ``*.mcap`` in DIR, builds chunks of the next second of q' (32 waypoints),
trains with a progress bar and writes RUN/ckpt-NNNNNNN.pt every K steps and
RUN/loss.csv (RUN/loss.png with matplotlib). Rerunning with the same RUN resumes
from its last checkpoint; one of another representation, scene or shape is refused.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from realissim.policy.cfm import (
    CheckpointMismatch,
    DemoArrays,
    PolicyConfig,
    build_dataset,
    train,
)
from realissim.policy.cfm.config import REPRESENTATIONS
from realissim.protocol.cli import add_common, entry

log = logging.getLogger("realissim.train")


def load_demos(folder: str | Path, include_failed: bool = False) -> list[DemoArrays]:
    """Every recording in ``folder`` as ``DemoArrays`` (failed ones skipped unless asked)."""
    from realissim.protocol.recording import load_folder

    demos = []
    for rec in load_folder(folder):
        if len(rec) < 2:
            log.warning("%s: fewer than 2 states, skipped", rec.path)
            continue
        if rec.success is False and not include_failed:
            log.info("%s: a failed demo, skipped (--include-failed keeps it)", rec.path)
            continue
        demos.append(DemoArrays(t=rec.t, q=rec.q, q_des=rec.q_des,
                                body_names=tuple(rec.body_names), body_pos=rec.body_pos,
                                body_quat=rec.body_quat, commands=len(rec.commands),
                                success=rec.success, scene_hash=rec.scene_hash,
                                name=rec.path.name))
    return demos


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``realissim-train``."""
    p = argparse.ArgumentParser(prog="realissim-train", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    d = PolicyConfig()
    p.add_argument("--demos", required=True, help="folder of MCAP recordings")
    p.add_argument("--repr", choices=REPRESENTATIONS, default="state",
                   help="observation representation")
    p.add_argument("--out", required=True, help="run folder (checkpoints, loss log)")
    p.add_argument("--steps", type=int, default=20000, help="total optimiser steps")
    p.add_argument("--ckpt-every", type=int, default=1000, help="checkpoint every K steps")
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--channels", default=",".join(map(str, d.channels)),
                   help="U-Net widths per level, e.g. 64,128")
    p.add_argument("--cond-dim", type=int, default=d.cond_dim)
    p.add_argument("--flow-steps", type=int, default=d.flow_steps,
                   help="Euler steps at inference (saved with the policy)")
    p.add_argument("--body", default=d.body, help="the object the state representation sees")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ...")
    p.add_argument("--include-failed", action="store_true",
                   help="also learn from demos recorded as failed")
    p.add_argument("--no-resume", action="store_true",
                   help="refuse to run into a folder that already has checkpoints")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return add_common(p)


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = PolicyConfig(repr=args.repr, body=args.body, batch=args.batch, lr=args.lr,
                           channels=tuple(int(c) for c in args.channels.split(",")),
                           cond_dim=args.cond_dim, flow_steps=args.flow_steps, seed=args.seed)
    except ValueError as e:
        print(f"realissim-train: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if args.no_resume and any(out.glob("ckpt-*.pt")):
        print(f"realissim-train: {out} already holds checkpoints (--no-resume)", file=sys.stderr)
        return 2
    try:
        demos = load_demos(args.demos, args.include_failed)
        if not demos:
            raise ValueError(f"{args.demos}: no usable demonstrations")
        data = build_dataset(demos, cfg)
        log.info("%d demos, %d chunks, scene %s", len(demos), len(data), data.scene_hash)
        res = train(cfg, data, out, args.steps, args.ckpt_every, args.device,
                    progress=None if args.quiet else sys.stderr)
    except CheckpointMismatch as e:
        print(f"realissim-train: cannot resume: {e}", file=sys.stderr)
        return 3
    except (ValueError, OSError) as e:
        print(f"realissim-train: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"step": res.step, "checkpoints": [str(p) for p in res.checkpoints],
                      "resumed_from": str(res.resumed_from) if res.resumed_from else None,
                      "loss": res.losses[-1] if res.losses else None}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
