"""The ``twind`` command: serve a twin, run a bare router, list or check scenes."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys

from realissim.protocol.cli import add_common, entry
from realissim.protocol.keys import Keys
from realissim.protocol.session import (
    DEFAULT_ENDPOINT,
    EXIT_UNREACHABLE,
    SessionError,
    add_session_args,
    open_session,
)

from . import realtime
from .scene import SceneError, load_scene, shipped_scenes, with_real_camera_size

log = logging.getLogger("twind")


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # PyOpenGL (loaded by MuJoCo's EGL backend) announces a missing optional module at INFO
    logging.getLogger("OpenGL").setLevel(logging.DEBUG if verbose else logging.WARNING)


def _init_warp(device: str, verbose: bool) -> None:
    """Initialise warp before first use: no banner, and on a CPU run no CUDA-driver warning."""
    import importlib.util

    if importlib.util.find_spec("warp") is None:  # a command that will not need it
        return
    import warp as wp

    if verbose:
        wp.init()
        return
    wp.config.log_level = wp.LOG_WARNING  # the banner and "module load" lines are INFO
    if device.startswith("cuda"):
        wp.init()
        return
    # the missing-driver warning is printed by warp's native library, whatever its log level
    sys.stderr.flush()
    saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def _install_signals(stop) -> None:
    def handler(signum, _frame):
        log.info("signal %s: shutting down", signal.Signals(signum).name)
        stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def _open_router(args):
    listen = args.listen or ([] if args.zenoh_config else [DEFAULT_ENDPOINT])
    try:
        return open_session("router", listen, args.connect, args.zenoh_config,
                            not args.no_shm, secure=args.secure), listen
    except (SessionError, ValueError) as e:  # a busy port, a bad endpoint or --secure file
        print(f"twind: error: {e}", file=sys.stderr)
        raise SystemExit(EXIT_UNREACHABLE) from None


def cmd_serve(args) -> int:
    """Run the twin daemon until SIGINT/SIGTERM (or --duration)."""
    from .server import TwinConflict, TwinServer
    from .twin import Twin

    if not 0.01 <= args.switch_interval_ms <= 100:
        print(f"twind: --switch-interval-ms must lie in [0.01, 100], got "
              f"{args.switch_interval_ms}", file=sys.stderr)
        return 2
    try:
        tick_cpus = realtime.parse_cpus(args.tick_cpus) if args.tick_cpus else None
        if args.tick_priority:
            realtime.check_priority(args.tick_priority)
    except ValueError as e:
        print(f"twind: --tick-cpus/--tick-priority: {e}", file=sys.stderr)
        return 2
    try:
        scene = load_scene(args.scene)
        if args.real_camera_size:  # the same lenses delivering smaller images (the demo's lab)
            scene = with_real_camera_size(scene, *args.real_camera_size)
    except SceneError as e:
        print(f"twind: {e}", file=sys.stderr)
        return 2
    if args.correction_iterations is not None:
        if not 0 <= args.correction_iterations <= 50:
            print(f"twind: --correction-iterations must lie in 0..50, got "
                  f"{args.correction_iterations}", file=sys.stderr)
            return 2
        # a higher tick rate leaves less time per tick: fewer refinement steps per frame
        scene.correction = dataclasses.replace(scene.correction,
                                               iterations=args.correction_iterations)
    if args.correction_pipelined:
        scene.correction = dataclasses.replace(scene.correction, pipelined=True)
    rate = args.rate or scene.physics.rate
    if abs(rate - scene.physics.rate) > 1e-9:
        scene.physics.rate = rate  # the physics dt follows the tick rate
    # one online world steps 7x faster in MuJoCo's C engine than on the GPU (bench/RESULTS.md);
    # --device cuda moves rendering and correction to the GPU
    backend = args.backend or "mujoco"
    twin = Twin(scene, backend=backend, device=args.device, mode=args.mode)
    if not args.no_correction and any(c.real for c in scene.cameras):
        from .correction import SimClock, VisualCorrector, WallClock

        # in lockstep the world runs on sim time: a frame is as old as the sim time behind it
        twin.corrector = VisualCorrector(scene, twin.model.mjm, twin.model.idx,
                                         device=args.device, clock=SimClock()
                                         if args.lockstep is not None else WallClock())
    if args.start_from:
        from .core import StateFileError

        try:
            twin.load(args.start_from, args.start_index)
        except (StateFileError, OSError, IndexError) as e:
            print(f"twind: --start-from: {e}", file=sys.stderr)
            return 2
    views = None
    if args.renders == "on" or (args.renders == "auto" and args.device == "cuda"):
        from .renders import SceneViews, private_device

        if not args.view_hz >= 0:
            print(f"twind: --view-hz must be >= 0, got {args.view_hz}", file=sys.stderr)
            return 2
        rdev = private_device(args.device)
        try:
            views = SceneViews(scene, twin.model.mjm, twin.model.idx, rdev, view_hz=args.view_hz)
        except Exception as e:  # the worker's own CUDA context failed: share the tick's device
            if rdev == args.device:
                raise
            log.warning("renders on %s failed (%s); rendering on %s", rdev, e, args.device)
            views = SceneViews(scene, twin.model.mjm, twin.model.idx, args.device,
                               view_hz=args.view_hz)
    lockstep = None
    if args.lockstep is not None:
        from .lockstep import Lockstep

        try:
            lockstep = Lockstep(args.lockstep)
        except ValueError as e:
            print(f"twind: --lockstep: {e}", file=sys.stderr)
            return 2
    session, listen = _open_router(args)
    server = TwinServer(twin, session, Keys(args.twin), rate, backend, args.device,
                        record_dir=args.record or args.record_dir, lockstep=lockstep,
                        views=views, record_frames=args.record_frames)
    try:
        server.open()
    except TwinConflict as e:
        print(f"twind: {e}", file=sys.stderr)
        session.close()
        return 3
    _install_signals(server.stop)
    # every thread that wants the GIL waits up to this long while another holds it: at
    # 240 Hz a tick has 4.2 ms, Python's default 5 ms would stall whole ticks
    sys.setswitchinterval(args.switch_interval_ms / 1e3)
    # the tick runs on this thread; the session's and workers' threads exist already, so
    # they keep the process's CPUs and normal policy
    if tick_cpus is not None:
        realtime.pin_thread(tick_cpus)
    if args.tick_priority:
        why = realtime.set_fifo_priority(args.tick_priority)
        if why is not None:
            server.event("warning", f"--tick-priority {args.tick_priority}: {why}", "twind",
                         "warning")
    try:
        if args.record:
            server.start_recording(with_frames=args.record_frames)
        # the server's "twind started" event names scene, rate and backend: only the rest here
        log.info("rs/%s on %s, scene file %s, device %s, GIL switch %g ms, tick thread %s%s",
                 args.twin, listen or "config", scene.path, args.device,
                 sys.getswitchinterval() * 1e3, realtime.describe_thread(),
                 f", lockstep (lag {args.lockstep:g} s)" if lockstep else "")
        server.run(args.duration)
    finally:
        server.close()
        session.close()
        log.info("twind stopped after %d ticks, %d overruns", server.loop.ticks,
                 server.loop.overruns)
    return 0


DEMO_MODULE = "realissim.clients.demo"


def cmd_demo(args) -> int:
    """Replace this process with ``python -m realissim.clients.demo <args>``."""
    argv = [sys.executable, "-m", DEMO_MODULE, *args.demo_args]
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, argv)
    return 1  # unreachable: execv does not return


def cmd_router(args) -> int:
    """Run a bare Zenoh router (a hub for clients when no twind runs)."""
    import threading

    session, listen = _open_router(args)
    stop = threading.Event()
    _install_signals(stop.set)
    log.info("zenoh router on %s", listen)
    stop.wait(args.duration)
    session.close()
    return 0


def cmd_scenes(_args) -> int:
    """List the shipped scenes."""
    for name in shipped_scenes():
        print(name)
    return 0


def cmd_check(args) -> int:
    """Validate a scene file and print a summary."""
    try:
        s = load_scene(args.scene)
    except SceneError as e:
        print(f"invalid: {e}", file=sys.stderr)
        return 2
    print(f"{s.name}: {len(s.bodies)} bodies "
          f"({', '.join(f'{b.name}: {len(b.spheres)} spheres' for b in s.bodies)}), "
          f"{len(s.cameras)} cameras ({sum(c.real for c in s.cameras)} real), "
          f"{s.physics.rate:g} Hz x {s.physics.substeps} substeps, hash {s.hash}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``twind``."""
    p = argparse.ArgumentParser(prog="twind", description="Real-is-Sim twin daemon")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("serve", help="run the twin daemon")
    s.add_argument("--scene", default="pusht.yaml",
                   help="scene file, or the name of a shipped scene (default pusht.yaml)")
    s.add_argument("--rate", type=float, default=None, help="tick rate in Hz (default: scene)")
    s.add_argument("--real-camera-size", type=int, nargs=2, metavar=("W", "H"), default=None,
                   help="resize every real camera of the scene (K rescaled: the same lens)")
    s.add_argument("--correction-iterations", type=int, default=None, metavar="N",
                   help="refinement iterations per new frame (default: the scene's "
                   "correction.iterations); fewer keep a fast tick within its period")
    s.add_argument("--correction-pipelined", action="store_true",
                   help="read each tick's refinement at the next tick, so it runs on the "
                   "GPU beside the physics and publishing (a frame acts one tick later)")
    s.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="where rendering and correction run (warp device)")
    s.add_argument("--backend", choices=("mujoco", "mujoco-warp"), default=None,
                   help="physics backend (default mujoco: for one world it beats the GPU)")
    s.add_argument("--mode", choices=("online", "offline"), default="online")
    s.add_argument("--no-correction", action="store_true",
                   help="never apply visual forces, even in online mode")
    s.add_argument("--renders", choices=("auto", "on", "off"), default="auto",
                   help="render on a worker thread beside the tick: virtual cameras on "
                   "render/<cam> at their scene rate, the twin's view of each real camera on "
                   "view/<cam> (auto: on with --device cuda; on the CPU a 240x240 render "
                   "costs ~80 ms)")
    s.add_argument("--view-hz", type=float, default=2.0,
                   help="rate of the twin's views of the real cameras, for dashboards "
                   "(0 = none; default 2)")
    s.add_argument("--lockstep", type=float, nargs="?", const=0.05, default=None,
                   metavar="LAG_S",
                   help="advance in step with a simulated world (realissim-lab --lockstep): "
                   "each tick waits for frames at most LAG_S of sim time old (default 0.05)")
    s.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    s.add_argument("--record", metavar="DIR", default=None,
                   help="record from the start into DIR (one MCAP file per recording; "
                   "ctl/record starts new ones there)")
    s.add_argument("--record-frames", action="store_true",
                   help="every recording (--record, ctl/record) also holds the real cameras' "
                   "frames (realissim-camera replay needs them; 3 cameras of 480x270 rgb8 at "
                   "30 Hz add ~35 MB/s before compression)")
    s.add_argument("--record-dir", metavar="DIR", default="recordings",
                   help="the only folder ctl/record may write into (default ./recordings; "
                   "--record sets it too)")
    s.add_argument("--start-from", metavar="STATE", default=None,
                   help="continue from a saved twin state (.npz written by Twin.save / "
                   "TwinState.save, twind eval --save-failures) instead of the scene's "
                   "initial state")
    s.add_argument("--start-index", type=int, default=0, metavar="K",
                   help="which world of a multi-state --start-from file (default 0)")
    s.add_argument("--switch-interval-ms", type=float, default=0.5, metavar="MS",
                   help="the GIL's switch interval while serving (default 0.5; Python's own "
                   "is 5): how long a Zenoh callback or the render worker may keep the tick "
                   "thread waiting each time the tick releases the GIL")
    s.add_argument("--tick-cpus", default=None, metavar="LIST",
                   help="pin the tick thread to these CPUs, e.g. 2,3 or 2-3 (default: the "
                   "process's); keep them free of the lab, the grabbers and the follower")
    s.add_argument("--tick-priority", type=int, default=0, metavar="P",
                   help="run the tick thread SCHED_FIFO at this priority, 1-99 (default 0: "
                   "normal); needs CAP_SYS_NICE or an rtprio limit, else a warning on events")
    add_session_args(s, default_mode="router")
    s.set_defaults(fn=cmd_serve)

    r = sub.add_parser("router", help="run a bare Zenoh router for clients")
    add_session_args(r, default_mode="router")
    r.add_argument("--duration", type=float, default=None)
    r.set_defaults(fn=cmd_router)

    # the demo is a client (realissim-demo): twind runs it as a process, never imports it
    dm = sub.add_parser("demo", add_help=False,
                        help="the whole online loop without hardware: twin, lab, follower, "
                        "scripted expert (and dashboard); runs realissim-demo with these "
                        "arguments (see realissim-demo --help)")
    dm.set_defaults(fn=cmd_demo)

    from . import collect_cli, eval_cli, render_demos

    eval_cli.add_parser(sub)
    collect_cli.add_parser(sub)
    render_demos.add_parser(sub)
    from .scenebuild import cli as scenebuild_cli  # twind scene build
    scenebuild_cli.add_parser(sub)

    sc = sub.add_parser("scenes", help="list the shipped scenes")
    sc.set_defaults(fn=cmd_scenes)
    ch = sub.add_parser("check-scene", help="validate a scene file")
    ch.add_argument("scene")
    ch.set_defaults(fn=cmd_check)

    ev = sub.add_parser("eval-expert", help="the scripted PushT expert offline, in-process, "
                        "from random starts: its success rate")
    ev.add_argument("--episodes", type=int, default=20, help="number of random starts")
    ev.add_argument("--scene", default="pusht", help="scene file or shipped scene name")
    ev.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    ev.add_argument("--timeout", type=float, default=60.0,
                    help="give up an episode after this many seconds of sim time")
    ev.add_argument("--json", default=None, metavar="FILE", help="write the result as JSON")
    ev.set_defaults(fn=lambda a: __import__("realissim.twind.expert_eval",
                                            fromlist=["cmd_eval_expert"]).cmd_eval_expert(a))
    return add_common(p)


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``twind`` console script."""
    p = build_parser()
    args, extra = p.parse_known_args(argv)
    if args.cmd == "demo":
        args.demo_args = extra  # realissim-demo parses (and rejects) its own arguments
    elif extra:
        p.error(f"unrecognized arguments: {' '.join(extra)}")
    _setup_logging(args.verbose)
    if args.cmd in ("serve", "eval", "eval-expert"):
        _init_warp(getattr(args, "device", None) or "cpu", args.verbose)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
