"""realissim-follower: the real robot follows the twin's q at 1 kHz.

    realissim-follower --fake                      # in-process fake Franka
    realissim-follower --lab                       # the stand-in world's robot
    realissim-follower --franka 172.16.0.2         # a real Panda (pylibfranka)

Subscribes ``robot/q``, runs the core (Ruckig + safety stops) at 1 kHz against the
backend, publishes ``robot/measured`` (decimated) and an ``events`` message on every
status change, and holds a liveliness token ``alive/follower/<id>``. SIGINT/SIGTERM
brake to rest, finish the motion and exit 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import zenoh

from realissim.protocol.cli import add_common, entry
from realissim.protocol.events import EventPublisher
from realissim.protocol.keys import Keys, check_name
from realissim.protocol.limits import DOF
from realissim.protocol.messages import ProtocolError, RobotMeasured, RobotQ
from realissim.protocol.session import add_session_args, session_from_args

from .backend import Backend, BackendError
from .core import FAR, MAX_SCALE, STOPPED, Follower, FollowerConfig, FollowerError
from .fake import FakeFranka, FrankaReflex
from .loop import LoopStats, drain, run

log = logging.getLogger("realissim.follower")
EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_REFUSED = 0, 1, 2, 3


def build_parser() -> argparse.ArgumentParser:
    """The command line of realissim-follower."""
    p = argparse.ArgumentParser(prog="realissim-follower", description=__doc__.split("\n")[0])
    b = p.add_mutually_exclusive_group(required=True)
    b.add_argument("--fake", action="store_true", help="in-process fake Franka (wall time)")
    b.add_argument("--lab", action="store_true", help="the robot of realissim-lab over Zenoh")
    b.add_argument("--franka", metavar="IP", help="a real Franka via pylibfranka, e.g. 172.16.0.2")
    d = FollowerConfig()
    p.add_argument("--velocity-scale", type=float, default=d.velocity_scale,
                   help=f"fraction of Franka's joint velocity limits, at most {MAX_SCALE} "
                   "(default %(default)s)")
    p.add_argument("--acceleration-scale", type=float, default=d.acceleration_scale,
                   help=f"fraction of the acceleration limits, at most {MAX_SCALE} "
                   "(default %(default)s)")
    p.add_argument("--jerk-scale", type=float, default=d.jerk_scale,
                   help=f"fraction of the jerk limits, at most {MAX_SCALE} (default %(default)s)")
    p.add_argument("--stale-ms", type=float, default=d.stale_s * 1e3,
                   help="stop when the newest twin q is older (default %(default)s ms)")
    p.add_argument("--jump-rad", type=float, default=d.jump_rad,
                   help="stop when a twin tick moves a joint further (default %(default)s rad)")
    p.add_argument("--resume-count", type=int, default=d.resume_count,
                   help="consecutive good twin messages before (re)engaging")
    p.add_argument("--near-rad", type=float, default=d.near_rad,
                   help="robot-to-twin distance allowed to engage (default %(default)s rad)")
    p.add_argument("--allow-slow-move", action="store_true",
                   help="if the robot is far from the twin, move there slowly without asking")
    p.add_argument("--slow-scale", type=float, default=d.slow_scale,
                   help="velocity/acceleration scale of that slow move (default %(default)s)")
    p.add_argument("--publish-hz", type=float, default=100.0,
                   help="rate of robot/measured, 1..1000 Hz (default %(default)s)")
    p.add_argument("--wait-twin-s", type=float, default=0.0,
                   help="give up if no twin q arrives in this time (0: wait forever)")
    p.add_argument("--id", default="0", help="follower id in its liveliness token")
    p.add_argument("--fake-q", metavar="Q1,...,Q7", default=None,
                   help="fake robot start q, e.g. --fake-q=-0.3,0.3,0,-2.5,0,2.8,0.4 "
                   "(default: the twin's first q)")
    p.add_argument("--fake-max-lost", type=int, default=100,
                   help="fake: lost cycles in a row before communication_constraints_violation")
    p.add_argument("--lab-wait-s", type=float, default=10.0,
                   help="lab: how long to wait for the lab robot's first state")
    p.add_argument("--lab-stale-s", type=float, default=0.5,
                   help="lab: stop when the lab robot's newest state is older (slow machines)")
    p.add_argument("--no-realtime", action="store_true",
                   help="franka: run without a realtime kernel (RealtimeConfig.kIgnore)")
    p.add_argument("-v", "--verbose", action="store_true")
    add_session_args(p)
    return add_common(p)


def config_from_args(args: argparse.Namespace) -> FollowerConfig:
    """FollowerConfig from the command line (ValueError names a bad option)."""
    return FollowerConfig(velocity_scale=args.velocity_scale,
                          acceleration_scale=args.acceleration_scale, jerk_scale=args.jerk_scale,
                          slow_scale=args.slow_scale, stale_s=args.stale_ms / 1e3,
                          jump_rad=args.jump_rad, resume_count=args.resume_count,
                          near_rad=args.near_rad)


def parse_q(text: str) -> np.ndarray:
    """Seven comma-separated joint values."""
    try:
        q = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise ValueError(f"--fake-q {text!r} is not 7 comma-separated numbers") from None
    if q.shape != (DOF,) or not np.all(np.isfinite(q)):
        raise ValueError(f"--fake-q needs {DOF} finite numbers, got {q.size}")
    return q


class Wire:
    """The follower's Zenoh side: twin inbox, measured/events publishers, liveliness."""

    def __init__(self, session: zenoh.Session, keys: Keys, ident: str):
        self.keys, self.source = keys, f"follower/{ident}"
        self.inbox: deque = deque(maxlen=1024)
        self.first = threading.Event()
        self.latest_q: np.ndarray | None = None
        cc = zenoh.CongestionControl
        self.pub_measured = session.declare_publisher(keys.robot_measured, express=True,
                                                      congestion_control=cc.DROP)
        self.events = EventPublisher(session, keys, self.source, log)
        self.sub = session.declare_subscriber(keys.robot_q, self._on_q)
        self.token = session.liveliness().declare_token(keys.alive("follower", ident))
        self.seq = 0

    def _on_q(self, sample: zenoh.Sample) -> None:
        t = time.monotonic()
        try:
            msg = RobotQ.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self.inbox.append(("bad", str(e), t))
            self.event("rejected", str(e), "warning", key=str(sample.key_expr))
            return
        self.inbox.append(("q", msg, t))
        self.latest_q = msg.q
        self.first.set()

    def event(self, kind: str, reason: str, level: str = "info", **detail: Any) -> None:
        """Publish an event and log it (both rate-limited: see protocol.events)."""
        self.events.event(kind, reason, level, **detail)

    def measured(self, q: np.ndarray, dq: np.ndarray, core: Follower) -> None:
        """Publish one robot/measured message."""
        msg = RobotMeasured(self.seq, time.time(), q, dq, core.status, core.tracking_error(q),
                            core.twin_seq)
        self.seq += 1
        try:
            self.pub_measured.put(msg.encode())
        except Exception as e:
            log.debug("measured publish failed: %s", e)
        self.events.flush()  # a flood of bad twin messages is over: say how many were dropped

    def close(self) -> None:
        """Undeclare everything (events last, after reporting what was suppressed)."""
        self.events.close()
        for h in (self.token, self.sub, self.pub_measured):
            try:
                h.undeclare()
            except Exception as e:
                log.debug("undeclare failed: %s", e)


def make_backend(args: argparse.Namespace, session: zenoh.Session, keys: Keys,
                 twin_q: np.ndarray) -> Backend:
    """The backend chosen on the command line."""
    if args.fake:
        q0 = parse_q(args.fake_q) if args.fake_q else twin_q
        return FakeFranka(q0, clock=time.monotonic, max_lost_in_a_row=args.fake_max_lost)
    if args.lab:
        from .lab import LabBackend

        return LabBackend(session, keys, wait_s=args.lab_wait_s, stale_s=args.lab_stale_s)
    from .franka import FrankaBackend

    return FrankaBackend(args.franka, realtime=not args.no_realtime)


def confirm_slow_move(distance: float, joint: int, slow_scale: float) -> bool:
    """Ask on the terminal whether to move slowly to the twin's q (False without a tty)."""
    if not sys.stdin.isatty():
        return False
    prev = signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C answers no
    try:
        ans = input(f"The robot is {distance:.3f} rad from the twin's q (joint {joint}). Move "
                    f"there slowly at {slow_scale:.0%} speed? [y/N] ")
    except (KeyboardInterrupt, EOFError):
        return False
    finally:
        signal.signal(signal.SIGINT, prev)
    return ans.strip().lower() in ("y", "yes")


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of realissim-follower."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = config_from_args(args)
        check_name(args.id, "follower id")
        keys = Keys(args.twin)
        if args.fake_q:
            parse_q(args.fake_q)
        if not 1.0 <= args.publish_hz <= 1.0 / cfg.dt:
            raise ValueError(f"--publish-hz must lie in [1, {1.0 / cfg.dt:.0f}], "
                             f"got {args.publish_hz}")
    except ValueError as e:
        print(f"realissim-follower: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    if args.franka:
        from .franka import check_pylibfranka

        try:
            check_pylibfranka()  # a missing package is reported before any network wait
        except BackendError as e:
            print(f"realissim-follower: error: {e}", file=sys.stderr)
            return EXIT_ERROR

    stop = threading.Event()
    hard = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        if stop.is_set():
            hard.set()  # a second signal: leave now
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    session = session_from_args(args)
    wire = Wire(session, keys, args.id)
    backend: Backend | None = None
    try:
        log.info("waiting for the twin on %s", keys.robot_q)
        t_wait = time.monotonic()
        while not wire.first.wait(0.1):
            if stop.is_set():
                return EXIT_OK
            if args.wait_twin_s > 0 and time.monotonic() - t_wait > args.wait_twin_s:
                wire.event("follower", f"no twin q on {keys.robot_q} within "
                           f"{args.wait_twin_s} s", "error")
                return EXIT_ERROR
        backend = make_backend(args, session, keys, wire.latest_q)
        q_robot, _ = backend.read()
        twin_q = wire.latest_q
        d = np.abs(q_robot - twin_q)
        j = int(np.argmax(d))
        allow = args.allow_slow_move
        if d[j] > cfg.near_rad and not allow:
            allow = confirm_slow_move(float(d[j]), j + 1, cfg.slow_scale)
            if not allow:
                wire.event("follower", f"refusing to start: the robot is {d[j]:.3f} rad from "
                           f"the twin's q at joint {j + 1} (> {cfg.near_rad} rad); pass "
                           "--allow-slow-move to move there slowly", "error",
                           status=f"{STOPPED}:{FAR}")
                return EXIT_REFUSED
        core = Follower(q_robot, cfg, allow_slow_move=allow)
        wire.inbox.clear()  # the core wants a fresh, continuous stream
        decim = max(1, round(1.0 / (cfg.dt * args.publish_hz)))
        wire.event("follower", f"following twin {keys.twin!r} with the "
                   f"{'fake' if args.fake else 'lab' if args.lab else 'franka'} backend",
                   status=core.status, robot_q=q_robot)
        stats = LoopStats()
        count = [0]
        last = [q_robot, np.zeros(DOF)]

        def on_cycle(now: float, q: np.ndarray, dq: np.ndarray, c: Follower) -> None:
            last[0], last[1] = q, dq
            for ch in c.pop_events():
                lvl = "warning" if ch.status.startswith(("stopping", "stopped")) \
                    and not ch.status.endswith(":shutdown") else "info"  # asked to stop: normal
                wire.event("follower", f"{ch.previous} -> {ch.status}: {ch.reason}", lvl,
                           status=ch.status, previous=ch.previous)
            count[0] += 1
            if count[0] % decim == 0:
                wire.measured(q, dq, c)
            if count[0] % 5000 == 0 and stats.missed:
                log.info("%d cycles, %d missed so far", stats.cycles, stats.missed)

        run(core, backend, wire.inbox, stop.is_set, on_cycle, abort=hard.is_set, stats=stats)
        drain(core, wire.inbox)
        wire.measured(last[0], last[1], core)
        backend.stop()
        backend = None
        wire.event("follower", f"stopped after {stats.cycles} cycles in {stats.wall_s:.1f} s, "
                   f"{stats.missed} missed, max late {stats.max_late_ms:.2f} ms",
                   cycles=stats.cycles, missed=stats.missed, max_late_ms=stats.max_late_ms)
        return EXIT_OK
    except (FrankaReflex, BackendError, FollowerError) as e:
        wire.event("follower", f"{type(e).__name__}: {e}", "error", status="error")
        return EXIT_ERROR
    finally:
        if backend is not None:
            try:
                backend.stop()
            except Exception as e:  # already failing: report, do not mask the first error
                log.error("backend stop failed: %s", e)
        wire.close()
        session.close()


if __name__ == "__main__":
    sys.exit(main())
