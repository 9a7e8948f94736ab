"""``realissim-lab``: run the stand-in real world (cameras, ground truth, robot) on Zenoh."""

from __future__ import annotations

# MUJOCO_GL must be set before mujoco is imported: the package __init__ does it first
import argparse
import logging
import signal
import sys
import threading

from realissim.protocol.cli import add_common, entry
from realissim.protocol.keys import check_name
from realissim.protocol.session import add_session_args, session_from_args

from .config import DEFAULT_CONFIG, LabConfigError, load_config

log = logging.getLogger("realissim.lab")


def build_parser() -> argparse.ArgumentParser:
    """Command-line options of ``realissim-lab``."""
    p = argparse.ArgumentParser(
        prog="realissim-lab",
        description="The stand-in real world: publishes camera frames, ground truth and the "
        "robot's measured joints; follows joint commands from the follower's lab backend.")
    add_session_args(p)
    p.add_argument("--config", default=DEFAULT_CONFIG,
                   help=f"lab YAML (default: the shipped {DEFAULT_CONFIG})")
    p.add_argument("--id", default="0", help="liveliness id of this lab (rs/<twin>/alive/lab/ID)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance with the twin's state.sim_time instead of the wall clock")
    p.add_argument("--fps", type=float, default=None, help="camera rate (default from config)")
    p.add_argument("--width", type=int, default=None, help="render width (K is rescaled)")
    p.add_argument("--height", type=int, default=None, help="render height (K is rescaled)")
    p.add_argument("--cameras", default=None,
                   help="comma-separated subset of the configured cameras")
    p.add_argument("--no-shadows", action="store_true", help="render without shadows (faster)")
    p.add_argument("--renderer", choices=("opengl", "warp", "auto"), default=None,
                   help="camera renderer: MuJoCo's OpenGL (EGL), mujoco-warp's ray tracer "
                   "(no OpenGL needed) or auto: OpenGL where it starts, else warp "
                   "(default from config: opengl)")
    p.add_argument("--render-device", default=None,
                   help="warp renderer's device: auto, cpu, cuda or cuda:N (default auto)")
    p.add_argument("--duration", type=float, default=0.0,
                   help="exit after this many wall seconds (0: run until signalled)")
    g = p.add_argument_group("sim-to-real gap")
    g.add_argument("--block-offset", type=float, nargs=3, metavar=("DX", "DY", "DYAW_DEG"),
                   default=None, help="offset of the block's start pose (m, m, deg)")
    g.add_argument("--friction-scale", type=float, default=None)
    g.add_argument("--mass-scale", type=float, default=None)
    g.add_argument("--pixel-noise", type=float, default=None,
                   help="std of per-pixel Gaussian noise (0..255 units)")
    g.add_argument("--frame-latency", type=float, default=None,
                   help="extra seconds between capture and publication of a frame")
    g.add_argument("--light-scale", type=float, default=None,
                   help="multiply every light's intensity")
    g.add_argument("--seed", type=int, default=None, help="noise seed")
    p.add_argument("-v", "--verbose", action="store_true")
    return add_common(p)


def config_from_args(args: argparse.Namespace):
    """The LabConfig described by the command line (LabConfigError if invalid)."""
    cams = None
    if args.cameras:
        cams = [c.strip() for c in args.cameras.split(",") if c.strip()]
    cfg = load_config(args.config)
    try:
        return cfg.with_overrides(
            width=args.width, height=args.height, fps=args.fps, cameras=cams,
            shadows=False if args.no_shadows else None,
            renderer=args.renderer, render_device=args.render_device,
            block_offset=tuple(args.block_offset) if args.block_offset else None,
            friction_scale=args.friction_scale, mass_scale=args.mass_scale,
            pixel_noise=args.pixel_noise, frame_latency=args.frame_latency,
            light_scale=args.light_scale, seed=args.seed)
    except KeyError as e:
        raise LabConfigError(str(e.args[0])) from None


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``realissim-lab``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        check_name(args.id, "lab id")
        check_name(args.twin, "twin name")
        cfg = config_from_args(args)
    except (LabConfigError, ValueError) as e:
        parser.error(str(e))
    if args.duration < 0:
        parser.error("--duration must be >= 0")

    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    from .node import LabNode  # imports mujoco (after MUJOCO_GL is set)

    session = session_from_args(args)
    node = None
    try:
        node = LabNode(session, cfg, twin=args.twin, ident=args.id, lockstep=args.lockstep)
        log.info("lab up: twin %r, %s, cameras %s, %s renderer", args.twin,
                 "lockstep" if args.lockstep else "real time", [c.name for c in cfg.cameras],
                 cfg.render.backend)
        if not args.lockstep:
            # the physics thread must not wait 5 ms for the GIL while frames are encoded
            sys.setswitchinterval(0.0005)
        node.run(stop, args.duration)
    finally:
        if node is not None:
            node.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
