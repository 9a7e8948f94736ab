"""realissim-camera: publish a camera to the twin.

    realissim-camera opencv --device 0 --name front --calib front.yaml
    realissim-camera opencv --file demo.avi --loop --name front --encoding jpeg
    realissim-camera realsense --serial 123456789 --name left --calib pusht
    realissim-camera replay --recording demo.mcap --speed 1

Live backends publish ``camera/<name>/rgb`` (dropping frames rather than queueing
them when the network is slow), ``camera/<name>/info`` at start and every second
when the calibration is known, ``events`` (reconnects, drops), and hold the
liveliness token ``alive/camera/<name>``. A camera that fails is closed and
reopened with backoff. ``replay`` republishes a recording's frames unchanged.
SIGINT/SIGTERM stop it cleanly (exit 0); bad options exit 2, a camera that cannot
work exits 1.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from realissim.protocol.cli import add_common, entry
from realissim.protocol.keys import Keys, check_name
from realissim.protocol.messages import ENCODINGS
from realissim.protocol.session import add_session_args, session_from_args

from .base import CameraConfigError
from .calib import Calibration, calibration_from_twin, k_matrix, load_calibration

log = logging.getLogger("realissim.camera")
EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2
PROG = "realissim-camera"


def build_parser() -> argparse.ArgumentParser:
    """The command line of realissim-camera."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true")
    common.add_argument("--info-period", type=float, default=1.0, metavar="S",
                        help="seconds between camera/<name>/info messages (default 1)")
    add_session_args(common)

    live = argparse.ArgumentParser(add_help=False)
    live.add_argument("--name", required=True,
                      help="camera name: frames go to rs/<twin>/camera/<name>/rgb")
    live.add_argument("--encoding", choices=ENCODINGS, default="rgb8",
                      help="wire encoding of the frames (default rgb8; jpeg saves bandwidth)")
    live.add_argument("--jpeg-quality", type=int, default=90, metavar="Q",
                      help="JPEG quality 1..100 (default 90)")
    live.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                      help="pinhole intrinsics in pixels (override the backend's and --calib's)")
    live.add_argument("--calib", metavar="FILE.yaml",
                      help="calibration YAML with K and T_world_cam, or 'twin' (also a scene "
                      "name or file): the camera of the scene the twin runs")
    live.add_argument("--log-period", type=float, default=5.0, metavar="S",
                      help="seconds between statistics log lines (default 5)")

    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.split("\n")[2:]))
    sub = p.add_subparsers(dest="backend", required=True, metavar="BACKEND")
    o = sub.add_parser("opencv", parents=[common, live], help="OpenCV device or video file")
    src = o.add_mutually_exclusive_group(required=True)
    src.add_argument("--device", type=int, metavar="INDEX", help="capture device index")
    src.add_argument("--file", metavar="PATH", help="video file (paced at its fps)")
    o.add_argument("--loop", action="store_true", help="file: start again at its end")
    o.add_argument("--fps", type=float, help="file: pace at this rate instead of the file's; "
                   "device: requested rate")
    o.add_argument("--width", type=int, help="device: requested width")
    o.add_argument("--height", type=int, help="device: requested height")

    r = sub.add_parser("realsense", parents=[common, live], help="Intel RealSense colour stream")
    r.add_argument("--serial", help="serial number (default: the only device connected)")
    r.add_argument("--width", type=int, default=640)
    r.add_argument("--height", type=int, default=480)
    r.add_argument("--fps", type=int, default=30)
    r.add_argument("--timeout-ms", type=int, default=1000,
                   help="a frame later than this counts as a failure (default 1000)")

    y = sub.add_parser("replay", parents=[common], help="republish an MCAP recording's frames")
    y.add_argument("--recording", required=True, metavar="FILE.mcap")
    y.add_argument("--camera", action="append", default=[], metavar="NAME",
                   help="camera to replay (repeatable; default: every recorded camera)")
    y.add_argument("--speed", type=float, default=1.0,
                   help="pace: 1 as recorded, 2 twice as fast, 0 as fast as possible")
    y.add_argument("--max-gap", type=float, default=2.0, metavar="S",
                   help="cut longer pauses between recorded frames to this (default 2 s)")
    y.add_argument("--wait-subscriber", type=float, default=0.0, metavar="S",
                   help="wait up to S s for a subscriber of every camera before starting")
    return add_common(p)


def calibration_from_args(args: argparse.Namespace) -> Calibration:
    """The calibration given by --calib and --intrinsics (CameraConfigError if bad)."""
    cal = load_calibration(args.calib, args.name) if args.calib else Calibration()
    if args.intrinsics:
        # explicit intrinsics are for the frames as delivered: no size, so never rescaled
        cal = Calibration(k_matrix(*args.intrinsics), cal.T_world_cam, None, None,
                          cal.source or "--intrinsics", cal.from_twin)
    return cal


def check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Reject bad options with exit code 2 and a message naming the option."""
    def bad(msg: str) -> None:
        p.error(msg)  # exits 2

    try:
        Keys(args.twin)
    except ValueError as e:
        bad(f"--twin: {e}")
    if not (math.isfinite(args.info_period) and args.info_period > 0):
        bad(f"--info-period must be > 0, got {args.info_period}")
    if args.backend == "replay":
        if not (math.isfinite(args.speed) and args.speed >= 0):
            bad(f"--speed must be >= 0 (0: as fast as possible), got {args.speed}")
        if not (math.isfinite(args.max_gap) and args.max_gap > 0):
            bad(f"--max-gap must be > 0, got {args.max_gap}")
        if not (math.isfinite(args.wait_subscriber) and args.wait_subscriber >= 0):
            bad(f"--wait-subscriber must be >= 0, got {args.wait_subscriber}")
        if not Path(args.recording).is_file():
            bad(f"--recording {args.recording}: no such file")
        for c in args.camera:
            try:
                check_name(c, "--camera")
            except ValueError as e:
                bad(str(e))
        return
    try:
        check_name(args.name, "--name")
    except ValueError as e:
        bad(str(e))
    if not 1 <= args.jpeg_quality <= 100:
        bad(f"--jpeg-quality must lie in 1..100, got {args.jpeg_quality}")
    if not (math.isfinite(args.log_period) and args.log_period > 0):
        bad(f"--log-period must be > 0, got {args.log_period}")
    try:
        args.calibration = calibration_from_args(args)
    except CameraConfigError as e:
        bad(str(e))
    if args.backend == "opencv":
        if args.file is not None and not Path(args.file).is_file():
            bad(f"--file {args.file}: no such file")
        if args.device is not None and args.device < 0:
            bad(f"--device must be >= 0, got {args.device}")
        if args.loop and args.file is None:
            bad("--loop applies to --file only")
        if args.fps is not None and not (math.isfinite(args.fps) and args.fps > 0):
            bad(f"--fps must be > 0, got {args.fps}")
    if args.backend == "realsense" and args.serial is not None and not args.serial.strip():
        bad("--serial must not be empty")
    for what in ("width", "height", "fps", "timeout_ms"):
        v = getattr(args, what, None)
        if v is not None and v < 1:
            bad(f"--{what.replace('_', '-')} must be >= 1, got {v}")


def make_source(args: argparse.Namespace) -> Any:
    """The live camera source chosen on the command line (CameraConfigError if impossible)."""
    if args.backend == "opencv":
        from .opencv import OpenCVSource

        return OpenCVSource(args.device if args.file is None else args.file, args.width,
                            args.height, args.fps, args.loop)
    from .realsense import RealSenseSource, import_pyrealsense2

    import_pyrealsense2()  # fail now, not after connecting to the twin
    return RealSenseSource(args.serial, args.width, args.height, args.fps, args.timeout_ms)


def _install_signals(stop: threading.Event) -> None:
    def on_signal(signum: int, _frame: Any) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def run_live(args: argparse.Namespace, stop: threading.Event) -> int:
    """Grab and publish one live camera until stopped."""
    from .publisher import CameraWire, Grabber, GrabberConfig

    try:
        source = make_source(args)
    except CameraConfigError as e:  # e.g. pyrealsense2 missing
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    session = session_from_args(args)
    try:
        cal = calibration_from_twin(session, Keys(args.twin), args.name, args.calibration)
    except CameraConfigError as e:  # --calib twin and no twin answers
        print(f"{PROG}: error: {e}", file=sys.stderr)
        session.close()
        return EXIT_ERROR
    cfg = GrabberConfig(args.name, args.encoding, args.jpeg_quality, args.info_period,
                        args.log_period, calibration=cal)
    wire = CameraWire(session, Keys(args.twin), [args.name], "drop", f"camera/{args.name}")
    grabber = Grabber(source, wire, cfg)
    try:
        wire.event("camera", f"{args.name}: publishing {source.name} as {args.encoding} on "
                   f"{Keys(args.twin).camera_rgb(args.name)}", camera=args.name)
        grabber.start()
        while not stop.is_set() and not grabber.done.is_set():
            stop.wait(0.1)
        grabber.stop()
        if grabber.failure is not None:
            print(f"{PROG}: error: {grabber.failure}", file=sys.stderr)
            return EXIT_ERROR
        return EXIT_OK
    finally:
        grabber.stop()
        wire.close()
        session.close()


def run_replay_cli(args: argparse.Namespace, stop: threading.Event) -> int:
    """Republish a recording's frames."""
    from .publisher import CameraWire
    from .replay import ReplaySource, run_replay

    try:
        source = ReplaySource(args.recording, args.camera or None)
    except CameraConfigError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return EXIT_USAGE  # the recording named on the command line is not usable
    session = session_from_args(args)
    wire = CameraWire(session, Keys(args.twin), source.cameras, "block", "camera/replay")
    try:
        log.info("replaying %d frames of %s from %s at speed %g", len(source),
                 source.cameras, source.path, args.speed)
        if args.wait_subscriber > 0:
            deadline = time.monotonic() + args.wait_subscriber
            while not wire.has_subscribers() and time.monotonic() < deadline:
                if stop.wait(0.02):
                    return EXIT_OK
            if not wire.has_subscribers():
                log.warning("no subscriber for every camera after %.1f s; replaying anyway",
                            args.wait_subscriber)
        run_replay(source, wire, stop, args.speed, args.max_gap, args.info_period)
        return EXIT_OK
    finally:
        wire.close()
        session.close()


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of realissim-camera."""
    p = build_parser()
    args = p.parse_args(argv)
    check_args(p, args)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    _install_signals(stop)
    if args.backend == "replay":
        return run_replay_cli(args, stop)
    return run_live(args, stop)


if __name__ == "__main__":
    sys.exit(main())
