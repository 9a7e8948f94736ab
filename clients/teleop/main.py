"""``realissim-teleop``: drive the twin's pusher in the table plane by hand or by the expert.

    realissim-teleop --connect tcp/127.0.0.1:7457 --twin twin [--device keyboard]
    realissim-teleop --expert [--start 0.6,-0.1,30]      # scripted PushT expert over Zenoh
    realissim-teleop --expert --episodes 30 --record demos [--seed 1]   # 30 recorded demos
    realissim-teleop --expert --from-starts --record virtual   # one demo per saved start state

The scene (robot, tool, bodies, goal) comes from the twin's ``scene`` queryable, so
teleop always agrees with the daemon; ``--scene demo.mcap`` takes it from a
recording instead. The expert's offline evaluation is ``twind eval-expert``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys

import numpy as np

from realissim.protocol import Keys, ProtocolError, SceneDescription
from realissim.protocol.cli import add_common, entry
from realissim.protocol.session import add_session_args, session_from_args

from .inputs import DEVICES, KEYMAPS, InputError

HELP_KEYS = {
    "arrows": "arrows or i/j/k/l move (shift = fast), r record, s stop (success), "
              "d discard, q quit",
    "wasd": "arrows or w/a/s/d move (shift = fast), r record, Enter stop (success), "
            "Backspace discard, q quit",
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``realissim-teleop``."""
    p = argparse.ArgumentParser(prog="realissim-teleop", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_session_args(p)
    p.set_defaults(wait=30.0)  # a twin starting up (the demo) may take this long to answer
    p.add_argument("--device", choices=DEVICES, default="keyboard", help="input device")
    p.add_argument("--keymap", choices=tuple(KEYMAPS), default="arrows",
                   help="keyboard layout: " + "; ".join(f"{k}: {v}" for k, v in HELP_KEYS.items()))
    p.add_argument("--scene", default=None, metavar="REC.mcap",
                   help="take the scene from a recording instead of the twin's scene queryable")
    p.add_argument("--height", type=float, default=None,
                   help="tip height above the table in m (default 0.0125 teleop, 0.01 expert)")
    p.add_argument("--speed", type=float, default=0.05, help="tip speed in m/s")
    p.add_argument("--fast-speed", type=float, default=0.15, help="tip speed with shift, m/s")
    p.add_argument("--rate", type=float, default=30.0,
                   help="command rate in Hz; keep it at most half the twin's tick rate, since "
                   "each new trajectory restarts from the q' the twin holds")
    p.add_argument("--waypoints", type=int, default=4, help="waypoints per command (1/60 s apart)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--record-dir", default="", help="a sub-folder of the twin's record folder "
                   "for the recordings (default: that folder itself; see twind --record-dir)")
    p.add_argument("--record-frames", action="store_true",
                   help="recordings this client starts also hold the cameras' frames")
    g = p.add_argument_group("scripted expert")
    g.add_argument("--expert", action="store_true", help="let the scripted PushT expert push")
    g.add_argument("--start", default=None, metavar="X,Y,YAW_DEG",
                   help="with --expert: first reset the block to this pose")
    g.add_argument("--timeout", type=float, default=60.0, help="expert: give up after this "
                   "many seconds of twin time")
    g.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    g.add_argument("--episodes", type=int, default=None, metavar="N",
                   help="with --expert: N episodes from random starts, each one recording")
    g.add_argument("--from-starts", action="store_true",
                   help="with --expert: one recorded episode from each saved start state of the "
                   "twin (twind serve --start-from STATES --mode offline, nothing attached; "
                   "--episodes N: the first N)")
    g.add_argument("--record", nargs="?", const="", default=None, metavar="DIR",
                   help="expert: record the run (with --episodes: every episode) on the twin, "
                   "ended with success true or false; DIR: a sub-folder of the twin's record "
                   "folder (default --record-dir)")
    g.add_argument("--json", default=None, metavar="FILE", help="write the result as JSON")
    p.add_argument("-v", "--verbose", action="store_true")
    return add_common(p)


def _parse_start(text: str) -> np.ndarray:
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise SystemExit(f"realissim-teleop: --start must be X,Y,YAW_DEG, got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise SystemExit("realissim-teleop: --start values must be finite")
    return np.array([x, y, math.radians(yaw)])


def _write_json(path: str | None, obj: dict) -> None:
    if path:
        with open(path, "w") as f:
            json.dump(obj, f, indent=2, default=float)


def cmd_episodes(args, scene, link) -> int:
    """N recorded expert episodes from seeded random starts or the twin's saved states."""
    from realissim.policy.expert import ExpertConfig

    from .episodes import EpisodeError, run_episodes

    cfg = ExpertConfig() if args.height is None else ExpertConfig(push_height=args.height)
    try:
        rep = run_episodes(link, scene, args.episodes, args.record or args.record_dir,
                           seed=args.seed, timeout=args.timeout, rate=args.rate,
                           m=args.waypoints, config=cfg, from_saved=args.from_starts,
                           out=lambda msg: print(msg, flush=True))
    except EpisodeError as e:
        print(f"realissim-teleop: {e}", file=sys.stderr)
        return 2
    print(f"expert: {rep.successes}/{len(rep.episodes)} episodes succeeded")
    _write_json(args.json, rep.to_dict())
    return 0 if rep.successes == len(rep.episodes) else 1


def cmd_expert(args, scene, link) -> int:
    """The scripted expert against a running twin."""
    from realissim.policy.driver import TipDriver
    from realissim.policy.expert import ExpertConfig, PushTExpert

    from .client import run_expert

    cfg = ExpertConfig() if args.height is None else ExpertConfig(push_height=args.height)
    expert = PushTExpert(scene, config=cfg, seed=args.seed)
    after = -1
    if args.start:
        ans = link.reset_block(expert.body, _parse_start(args.start), q=scene.robot.q_init)
        if not ans.get("ok"):
            print(f"realissim-teleop: reset refused: {ans.get('reason')}", file=sys.stderr)
            return 2
        after = int(ans.get("seq", -1))
    if args.record is not None:  # started after the reset: the recording begins at the start pose
        ans = link.record("start", note="expert", path=args.record or args.record_dir,
                          with_frames=args.record_frames).result(link.query_timeout + 1)
        if not ans.get("ok"):
            print(f"realissim-teleop: recording refused: {ans.get('reason')}", file=sys.stderr)
            return 2
        print(f"expert: recording to {ans.get('path')}")
    r = None
    try:
        r = run_expert(link, expert, TipDriver(expert.ik), args.rate, args.waypoints,
                       args.timeout, after_seq=after)
    except KeyError as e:  # the twin runs another scene than the --scene recording
        print(f"realissim-teleop: {e.args[0]}", file=sys.stderr)
        return 2
    finally:
        if args.record is not None:  # an interrupted run is kept, marked as no success
            ok = r is not None and r.success
            try:
                ans = link.record("stop", success=ok, note="expert" if r is not None else
                                  "expert interrupted").result(link.query_timeout + 1)
                print(f"expert: recording stopped (success={ok}): "
                      f"{ans.get('path', ans.get('reason'))}")
            except Exception as e:  # the twin went away: its own shutdown closes the file
                print(f"realissim-teleop: recording stop failed ({e})", file=sys.stderr)
    print(f"expert: {'success' if r.success else 'no success'} after {r.seconds:.1f} s, "
          f"error {1e3 * r.pos_err:.1f} mm / {r.yaw_err_deg:.1f} deg, {r.pushes} pushes")
    _write_json(args.json, {"success": r.success, "seconds": r.seconds, "pos_err": r.pos_err,
                            "yaw_err_deg": r.yaw_err_deg, "pushes": r.pushes})
    return 0 if r.success else 1


def cmd_teleop(args, scene, link) -> int:
    """Operator teleop with an input device."""
    from realissim.policy.driver import TipDriver
    from realissim.policy.ik import DEFAULT_HEIGHT, PlanarIK

    from .client import run_teleop
    from .inputs import open_device
    from .teleop import TeleopController

    height = DEFAULT_HEIGHT if args.height is None else args.height
    ik = PlanarIK.from_scene(scene, height=height)
    try:
        dev = open_device(args.device, args.keymap)
    except InputError as e:
        print(f"realissim-teleop: {e}", file=sys.stderr)
        return 2
    ctl = TeleopController(speed=args.speed, fast_speed=args.fast_speed,
                           height=scene.ground.z + height)

    def out(msg: str) -> None:
        print(msg, flush=True)

    out(f"teleop on rs/{link.keys.twin}: " + (HELP_KEYS[args.keymap] if args.device == "keyboard"
                                              else f"{args.device} input"))
    try:
        run_teleop(link, dev, TipDriver(ik), ctl, args.rate, args.waypoints, args.duration, out,
                   args.record_dir, args.record_frames)
    finally:
        dev.close()
    return 0


def scene_from_recording(path: str) -> SceneDescription:
    """The scene description stored in a recording (ValueError naming the problem)."""
    from realissim.protocol.recording import load_recording

    if not path.endswith(".mcap"):
        raise ValueError(f"--scene {path}: give a recording (.mcap); without --scene the scene "
                         "comes from the twin")
    return load_recording(path).scene


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``realissim-teleop`` console script."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.waypoints < 1 or args.rate <= 0:
        print("realissim-teleop: --waypoints must be >= 1 and --rate > 0", file=sys.stderr)
        return 2
    if args.episodes is not None and (not args.expert or args.episodes < 1 or args.start):
        print("realissim-teleop: --episodes N (>= 1) needs --expert and excludes --start",
              file=sys.stderr)
        return 2
    if args.from_starts and (not args.expert or args.start):
        print("realissim-teleop: --from-starts needs --expert and excludes --start",
              file=sys.stderr)
        return 2
    scene = None
    if args.scene:
        try:
            scene = scene_from_recording(args.scene)
        except ValueError as e:
            print(f"realissim-teleop: {e}", file=sys.stderr)
            return 2
    from .client import TwinLink

    try:
        keys = Keys(args.twin)
    except ValueError as e:
        print(f"realissim-teleop: {e}", file=sys.stderr)
        return 2
    session = session_from_args(args)
    link = TwinLink(session, keys)
    try:
        if scene is None:
            try:
                scene = link.scene(wait=args.wait if args.wait is not None else 1e9)
            except ProtocolError as e:
                print(f"realissim-teleop: the twin's scene is unusable: {e}", file=sys.stderr)
                return 2
        if args.episodes is not None or args.from_starts:
            return cmd_episodes(args, scene, link)
        if args.expert:
            return cmd_expert(args, scene, link)
        return cmd_teleop(args, scene, link)
    except TimeoutError as e:
        print(f"realissim-teleop: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        link.close()
        session.close()


if __name__ == "__main__":
    sys.exit(main())
