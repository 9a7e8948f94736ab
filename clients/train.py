"""``realissim-train``: train a flow-matching policy on recorded twin demonstrations.

    realissim-train --demos DIR --repr state|static|wrist|real --out RUN/ [--steps 20000]
                    [--virtual-demos VDIR [--virtual-weight W]]

Reads every ``*.mcap`` in DIR, builds chunks of the next second of q' (32 waypoints),
conditioned on the joints and the representation: ``state`` (the object's pose),
``static``/``wrist`` (a virtual camera's images, rendered from the recorded states by
``twind render-demos`` in a subprocess and cached by demos, camera and size) or
``real`` (the real camera frames recorded with the states);
trains with a progress bar and writes RUN/ckpt-NNNNNNN.pt every K steps and
RUN/loss.csv (RUN/loss.png with matplotlib). Rerunning with the same RUN resumes
from its last checkpoint; one of another representation, scene or shape is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np

from realissim.policy.cfm import (
    CheckpointMismatch,
    DemoArrays,
    PolicyConfig,
    build_mixed_dataset,
    train,
)
from realissim.policy.cfm.config import REPRESENTATIONS
from realissim.policy.cfm.images import (
    DemoImages,
    default_cache_dir,
    load_cache,
    newest_at_or_before,
    parse_size,
    resize,
)
from realissim.protocol.cli import add_common, entry

log = logging.getLogger("realissim.train")


def real_images(rec, camera: str, size: tuple[int, int]) -> DemoImages:
    """A recording's frames of real camera ``camera`` at ``size``; each state sees the newest
    frame not after it."""
    frames = rec.frames.get(camera)
    if frames is None or not len(frames):
        raise ValueError(f"{rec.path.name}: no frames of camera {camera!r} (recorded: "
                         f"{sorted(rec.frames) or 'none'}; record with frames, e.g. "
                         f"`twind serve --record-frames`)")
    imgs = np.stack([resize(frames.image(i), size) for i in range(len(frames))])
    return DemoImages(imgs, newest_at_or_before(frames.t, rec.t))


def load_demos(folder: str | Path, include_failed: bool = False, real_camera: str | None = None,
               size: tuple[int, int] = (96, 96)) -> list[DemoArrays]:
    """Every recording in ``folder`` as ``DemoArrays`` (failed ones skipped unless asked);
    with ``real_camera``, each with that camera's recorded frames."""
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
                                name=rec.path.name,
                                images=real_images(rec, real_camera, size)
                                if real_camera else None))
    return demos


def rendered_images(folder: str | Path, camera: str, size: tuple[int, int],
                    cache_dir: str | Path | None = None, device: str = "cpu"
                    ) -> dict[str, DemoImages]:
    """The twin's renders of every demo in ``folder`` (by file name), from its cache or made
    by ``twind render-demos`` in a subprocess (clients do not import the twin)."""
    cmd = [sys.executable, "-m", "realissim.twind.cli", "render-demos", "--demos", str(folder),
           "--camera", camera, "--size", f"{size[1]}x{size[0]}",
           "--cache-dir", str(cache_dir or default_cache_dir()), "--device", device]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        tail = "\n".join(r.stderr.strip().splitlines()[-5:])
        raise ValueError(f"twind render-demos failed ({r.returncode}): {tail}")
    path = json.loads(r.stdout.strip().splitlines()[-1])["cache"]
    meta, images = load_cache(path)
    if meta.get("camera") != camera or tuple(meta.get("size", ())) != tuple(size):
        raise ValueError(f"{path}: renders of {meta.get('camera')!r} at {meta.get('size')}, "
                         f"not {camera!r} at {list(size)}")
    return images


def with_images(demos: list[DemoArrays], images: dict[str, DemoImages]) -> list[DemoArrays]:
    """``demos`` with their images attached by recording name."""
    missing = [d.name for d in demos if d.name not in images]
    if missing:
        raise ValueError(f"no renders for {missing}")
    return [dataclasses.replace(d, images=images[d.name]) for d in demos]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``realissim-train``."""
    p = argparse.ArgumentParser(prog="realissim-train", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    d = PolicyConfig()
    p.add_argument("--demos", required=True, help="folder of MCAP recordings")
    p.add_argument("--virtual-demos", default=None, metavar="DIR",
                   help="folder of virtual demos (recorded on an offline twin started at "
                   "mined failure states: twind serve --start-from) mixed with --demos")
    p.add_argument("--virtual-weight", type=float, default=None, metavar="W",
                   help="chance that a training pair is virtual, in [0, 1] (default: in "
                   "proportion to the pairs)")
    p.add_argument("--repr", choices=REPRESENTATIONS, default="state",
                   help="observation representation")
    p.add_argument("--out", required=True, help="run folder (checkpoints, loss log)")
    p.add_argument("--steps", type=int, default=20000, help="total optimiser steps")
    p.add_argument("--ckpt-every", type=int, default=1000, help="checkpoint every K steps")
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--lr-decay-steps", type=int, default=d.lr_decay_steps,
                   help="cosine decay of --lr to 0 at this step (default 0: constant)")
    p.add_argument("--channels", default=",".join(map(str, d.channels)),
                   help="U-Net widths per level, e.g. 64,128")
    p.add_argument("--cond-dim", type=int, default=d.cond_dim)
    p.add_argument("--flow-steps", type=int, default=d.flow_steps,
                   help="Euler steps at inference (saved with the policy)")
    p.add_argument("--goal-hold", type=float, default=d.goal_hold, metavar="FRAC",
                   help="append FRAC of each demo's length as a hold at its goal, so that "
                   "progress 0.9 comes at the goal (e.g. 0.15; saved with the policy)")
    p.add_argument("--virtual-progress", choices=("elapsed", "remaining"),
                   default=d.virtual_progress,
                   help="progress labels of --virtual-demos: from 0 at their start, or "
                   "against the real demos' median length (saved with the policy)")
    p.add_argument("--rotation", choices=("quat", "matrix6"), default=d.rotation,
                   help="the state representation's orientation: the quaternion (w >= 0) or "
                   "the rotation matrix's first two columns (continuous through 180 deg)")
    p.add_argument("--body", default=d.body, help="the object the state representation sees")
    p.add_argument("--camera", default="", help="the image representations' camera "
                   "(default: top for static, wrist for wrist, front for real)")
    p.add_argument("--image-size", default="96x96", help="WIDTHxHEIGHT the encoder sees")
    p.add_argument("--vision-width", type=int, default=d.vision_width,
                   help="ResNet-18's first width (64 as torchvision; 16 for tiny tests)")
    p.add_argument("--cache-dir", default=None, help="where demo renders are cached "
                   f"(default {default_cache_dir()})")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ...")
    p.add_argument("--eager", action="store_true",
                   help="on CUDA, launch every kernel of a step (default for the state "
                   "representation: each step replays one captured CUDA graph)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's, one per core; on a small shared "
                   "machine 1 is often several times faster)")
    p.add_argument("--include-failed", action="store_true",
                   help="also learn from demos recorded as failed")
    p.add_argument("--no-resume", action="store_true",
                   help="refuse to run into a folder that already has checkpoints")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return add_common(p)


def _demos(folder: str, args, cfg: PolicyConfig) -> list[DemoArrays]:
    """The usable demos of ``folder`` with the images ``cfg``'s representation needs."""
    demos = load_demos(folder, args.include_failed,
                       cfg.camera if cfg.repr == "real" else None, cfg.image_size)
    if demos and cfg.repr in ("static", "wrist"):
        demos = with_images(demos, rendered_images(folder, cfg.camera, cfg.image_size,
                                                   args.cache_dir, args.device
                                                   if args.device.startswith("cuda")
                                                   else "cpu"))
    return demos


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    p = build_parser()
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.threads is not None:
        if args.threads < 1:
            p.error(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    try:
        img = dict(camera=args.camera, image_size=parse_size(args.image_size),
                   vision_width=args.vision_width) if args.repr != "state" else {}
        cfg = PolicyConfig(repr=args.repr, body=args.body, batch=args.batch, lr=args.lr,
                           lr_decay_steps=args.lr_decay_steps, rotation=args.rotation,
                           channels=tuple(int(c) for c in args.channels.split(",")),
                           cond_dim=args.cond_dim, flow_steps=args.flow_steps, seed=args.seed,
                           goal_hold=args.goal_hold,
                           virtual_progress=args.virtual_progress, **img)
    except ValueError as e:
        print(f"realissim-train: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if args.no_resume and any(out.glob("ckpt-*.pt")):
        print(f"realissim-train: {out} already holds checkpoints (--no-resume)", file=sys.stderr)
        return 2
    try:
        if args.virtual_weight is not None and args.virtual_demos is None:
            raise ValueError("--virtual-weight needs --virtual-demos")
        demos = _demos(args.demos, args, cfg)
        if not demos:
            raise ValueError(f"{args.demos}: no usable demonstrations")
        virtual = []
        if args.virtual_demos is not None:
            virtual = _demos(args.virtual_demos, args, cfg)
            if not virtual:
                raise ValueError(f"{args.virtual_demos}: no usable virtual demonstrations")
        data = build_mixed_dataset(demos, virtual, cfg, args.virtual_weight)
        log.info("%d demos (%d virtual), %d chunks, scene %s", len(demos) + len(virtual),
                 len(virtual), len(data), data.scene_hash)
        res = train(cfg, data, out, args.steps, args.ckpt_every, args.device,
                    progress=None if args.quiet else sys.stderr,
                    graph=False if args.eager else None)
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
