"""realissim-demo (also run by ``twind demo``): the whole online loop on one machine, no hardware.

Starts, as separate processes on a loopback Zenoh router: the twin (online, with
visual correction), the lab (the stand-in real world: its own physics and OpenGL
cameras), the follower (the lab's robot follows the twin's q), the scripted PushT
expert (pushes through the twin) or, with ``--policy CKPT``, a trained policy
(``realissim-policy``), and optionally the Rerun dashboard; prints how well the
twin tracks the lab's block (and, with a policy, where the lab's block ended up
against its goal), and shuts everything down on Ctrl-C.

On a CPU the lab renders small images and twin and lab run in lockstep (sim time);
with ``--device cuda`` the twin corrects at full resolution in real time.

A client like the others: it starts ``twind serve`` as a process and reads the wire,
so it imports nothing of the daemon.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from realissim.protocol.cli import add_common, entry
from realissim.protocol.keys import Keys
from realissim.protocol.messages import Event, LabTruth, ProtocolError, State
from realissim.protocol.poses import yaw_from_quat
from realissim.protocol.session import DEFAULT_PORT, SessionError, open_session

GOAL_TOL_MM, GOAL_TOL_DEG = 10.0, 5.0  # success, as the expert and `twind eval` score it


def _yaw_deg(qa: np.ndarray, qb: np.ndarray) -> float:
    """|yaw(a) - yaw(b)| in degrees, wrapped to [0, 180]."""
    e = yaw_from_quat(qa) - yaw_from_quat(qb)
    return abs(math.degrees(math.atan2(math.sin(e), math.cos(e))))


class _Tracker:
    """Pairs twin states with lab truth and keeps the errors: by sim time in lockstep (one
    clock), by wall clock in real time, where the twin's and the lab's sim clocks start apart
    (the error then includes how far the block moved during the twin's latency)."""

    def __init__(self, by_wall: bool = False) -> None:
        self.by_wall = by_wall
        self.truth: list[LabTruth] = []
        self.errors: list[tuple[float, float, float]] = []  # (sim time, mm, deg)
        self.lock = threading.Lock()

    def on_truth(self, sample) -> None:
        try:
            tr = LabTruth.decode(sample.payload.to_bytes())
        except ProtocolError:
            return  # not the lab's: nothing to compare
        with self.lock:
            self.truth.append(tr)
            del self.truth[:-400]

    def on_state(self, sample) -> None:
        try:
            st = State.decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        t = st.wall_time if self.by_wall else st.sim_time
        with self.lock:
            if not self.truth:
                return
            tr = min(self.truth, key=lambda m: abs(self._time(m) - t))
        if abs(self._time(tr) - t) > 0.02:
            return
        dp = np.linalg.norm(st.bodies.pos[0, :2] - tr.bodies.pos[0, :2]) * 1e3
        with self.lock:
            self.errors.append((st.sim_time, float(dp),
                                _yaw_deg(st.bodies.quat[0], tr.bodies.quat[0])))

    def _time(self, truth: LabTruth) -> float:
        return truth.stamp if self.by_wall else truth.sim_time


def _on_event(sample, engaged: threading.Event) -> None:
    """Set ``engaged`` once the follower reports that it follows the twin."""
    try:
        ev = Event.decode(sample.payload.to_bytes())
    except ProtocolError:
        return
    if ev.kind == "follower" and ev.detail.get("status") == "following":
        engaged.set()


def _await_follower(engaged: threading.Event, procs: dict, stop: threading.Event,
                    timeout: float = 120.0) -> bool:
    """Wait until the follower follows before anything moves the twin's robot: a twin that
    moved first leaves the robot too far from it, and the follower refuses to start (in real
    time the lab's cameras take seconds to come up, and the twin does not wait for them)."""
    t_end = time.monotonic() + timeout
    while not (engaged.wait(0.2) or stop.is_set()):
        f = procs.get("follower")
        if time.monotonic() > t_end or (f is not None and f.poll() is not None):
            return False
    return engaged.is_set()


def _report_goal(session, keys: Keys, tr: _Tracker) -> None:
    """Print where the lab's block ended up against its goal (the policy's result)."""
    from realissim.protocol.query import request
    from realissim.protocol.scene import SceneDescription

    try:
        scene = SceneDescription.from_wire(request(session, keys.scene, None, 5.0))
    except (TimeoutError, ProtocolError) as e:
        print(f"demo: no scene to read the goal from ({e})", flush=True)
        return
    with tr.lock:
        last = tr.truth[-1] if tr.truth else None
    body = scene.bodies[0] if scene.bodies else None
    if last is None or body is None or body.goal is None:
        print("demo: no lab truth or no goal to compare the block with", flush=True)
        return
    dp = 1e3 * float(np.linalg.norm(last.bodies.pos[0, :2] - np.asarray(body.goal.pos)[:2]))
    dy = _yaw_deg(last.bodies.quat[0], body.goal.quat)
    ok = dp < GOAL_TOL_MM and dy < GOAL_TOL_DEG
    print(f"demo: the lab's {body.name} ended {dp:.1f} mm / {dy:.1f} deg from its goal "
          f"({'within' if ok else 'outside'} {GOAL_TOL_MM / 10:g} cm / {GOAL_TOL_DEG:g} deg)",
          flush=True)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``realissim-demo`` (and ``twind demo``, which runs it)."""
    p = argparse.ArgumentParser(prog="realissim-demo", description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=30.0, help="seconds of twin time")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--width", type=int, default=192, help="camera width on the CPU")
    p.add_argument("--height", type=int, default=108, help="camera height on the CPU")
    p.add_argument("--fps", type=float, default=None,
                   help="the lab cameras' frame rate (default: 30 on the CPU, 60 with cuda)")
    p.add_argument("--renderer", choices=("opengl", "warp", "auto"), default=None,
                   help="the lab's camera renderer (default: opengl on the CPU; auto with cuda, "
                   "which is mujoco-warp's ray tracer where OpenGL does not start, as on a "
                   "headless GPU server)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    p.add_argument("--twin", default="twin")
    p.add_argument("--record", metavar="DIR", default=None, help="record the session")
    p.add_argument("--policy", metavar="CKPT", default=None,
                   help="push with this realissim-train checkpoint (realissim-policy, stopping "
                   "on its progress) instead of the scripted expert; the demo then reports "
                   "the lab block's distance to its goal")
    p.add_argument("--stop-progress", type=float, default=None,
                   help="with --policy: the runner's --stop-progress (default: its 0.9; 1: "
                   "push until --duration)")
    p.add_argument("--viz", metavar="OUT", default=None,
                   help="also run the dashboard: a .rrd path to save, or 'serve'")
    return add_common(p)


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``realissim-demo``."""
    p = build_parser()
    args = p.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 0):
        p.error(f"--duration must be > 0, got {args.duration}")
    if not (8 <= args.width <= 4096 and 8 <= args.height <= 4096):
        p.error(f"--width/--height must lie in 8..4096, got {args.width}x{args.height}")
    if not 1 <= args.port <= 65535:
        p.error(f"--port must lie in 1..65535, got {args.port}")
    if args.fps is not None and not (math.isfinite(args.fps) and 1 <= args.fps <= 240):
        p.error(f"--fps must lie in 1..240, got {args.fps}")
    if args.policy is not None and not Path(args.policy).is_file():
        p.error(f"--policy {args.policy}: no such checkpoint file")
    if args.policy is not None and importlib.util.find_spec("torch") is None:
        p.error("--policy needs torch (pip install torch==2.13.0, then '.[torch]')")
    if args.stop_progress is not None and args.policy is None:
        p.error("--stop-progress needs --policy")
    return run_demo(args)


def commands(args: argparse.Namespace, ep: str) -> dict[str, list[str]]:
    """The processes the demo starts (name -> argv), twind first; the lab renders with OpenGL
    in lockstep on the CPU, and in real time with ``--renderer auto`` (warp on a GPU server
    without OpenGL) at 60 fps with ``--device cuda``."""
    py = sys.executable
    twin = args.twin
    cuda = args.device == "cuda"
    w, h = (480, 270) if cuda else (args.width, args.height)
    common = ["--connect", ep, "--twin", twin]
    lock = [] if cuda else ["--lockstep"]
    fps = args.fps if getattr(args, "fps", None) else (60.0 if cuda else 30.0)
    renderer = getattr(args, "renderer", None) or ("auto" if cuda else "opengl")
    cmds = {
        # the twin's real cameras shrunk to the lab's image size (the same lenses)
        "twind": [py, "-m", "realissim.twind.cli", "serve", "--scene", "pusht.yaml",
                  "--real-camera-size", str(w), str(h), "--listen", ep, "--twin", twin,
                  "--device", args.device, *lock,
                  *(["--record", args.record] if args.record else [])],
        "lab": [py, "-m", "realissim.clients.lab.main", *common, *lock, "--width", str(w),
                "--height", str(h), "--fps", f"{fps:g}", "--renderer", renderer,
                *([] if cuda else ["--no-shadows"]),
                "--block-offset", "0.012", "0.006", "5"],
        "follower": [py, "-m", "realissim.clients.follower.main", "--lab", *common,
                     *([] if cuda else ["--stale-ms", "2000"]), "--lab-wait-s", "60"],
    }
    if getattr(args, "policy", None):
        stop = getattr(args, "stop_progress", None)
        cmds["policy"] = [py, "-m", "realissim.clients.policy_runner", *common, "--checkpoint",
                          str(args.policy), "--max-s", str(args.duration), "--wait", "120",
                          *(["--stop-progress", str(stop)] if stop is not None else []),
                          *(["--device", "cuda"] if cuda else [])]
    else:
        cmds["expert"] = [py, "-m", "realissim.clients.teleop.main", *common, "--expert",
                          "--timeout", str(args.duration), "--rate", "20"]
    if args.viz:
        cmds["viz"] = [py, "-m", "realissim.clients.viz", *common,
                       *(["--save", args.viz] if args.viz.endswith(".rrd") else [])]
    return cmds


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo until Ctrl-C or ``--duration`` s of twin time."""
    port = args.port
    ep = f"tcp/127.0.0.1:{port}"
    twin = args.twin
    folder = Path(tempfile.mkdtemp(prefix="realissim-demo-"))
    from .lab import headless_gl  # egl only where libEGL exists: else `import mujoco` fails

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("MUJOCO_GL", headless_gl())
    cmds = commands(args, ep)
    procs: dict[str, subprocess.Popen] = {}
    logs = {n: open(folder / f"{n}.log", "w") for n in cmds}
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"realissim demo: logs in {folder}; Ctrl-C to stop", flush=True)
    procs["twind"] = subprocess.Popen(cmds["twind"], stdout=logs["twind"],
                                      stderr=subprocess.STDOUT, env=env)
    session = None
    try:
        # wait for the twin's router while twind lives (a busy port makes it exit at once)
        while session is None:
            if stop.is_set():
                return 0
            if procs["twind"].poll() is not None:
                logs["twind"].flush()
                tail = (folder / "twind.log").read_text().strip().splitlines()[-1:]
                print(f"demo: twind exited ({procs['twind'].returncode}): "
                      f"{tail[0] if tail else 'no output'}", flush=True)
                return 1
            try:
                session = open_session("client", connect=[ep], wait=1.0)
            except SessionError:
                pass
        keys = Keys(twin)
        tr = _Tracker(by_wall=args.device == "cuda")
        subs = [session.declare_subscriber(keys.lab_truth, tr.on_truth),
                session.declare_subscriber(keys.state, tr.on_state)]
        engaged = threading.Event()
        subs.append(session.declare_subscriber(keys.events, lambda s: _on_event(s, engaged)))
        pushers = [n for n in cmds if n in ("expert", "policy")]
        for name in [n for n in cmds if n != "twind"]:
            if name in pushers and not _await_follower(engaged, procs, stop):
                if stop.is_set():
                    return 0
                print("demo: the follower never followed the twin; see "
                      f"{folder / 'follower.log'}", flush=True)
                return 1
            procs[name] = subprocess.Popen(cmds[name], stdout=logs[name],
                                           stderr=subprocess.STDOUT, env=env)
            print(f"  started {name}: {' '.join(cmds[name][2:5])} ...", flush=True)
        t_report = time.monotonic() + 5
        # no pairs at all (no lab truth, or clocks apart): stop on the wall clock all the same
        t_give_up = time.monotonic() + args.duration + 60.0
        while not stop.is_set():
            time.sleep(0.2)
            # the pusher (expert or policy) may finish before --duration; the rest must live
            dead = [n for n, p in procs.items()
                    if p.poll() is not None and n not in ("expert", "policy")]
            if dead:
                print(f"demo: {dead[0]} exited ({procs[dead[0]].returncode}); see "
                      f"{folder / (dead[0] + '.log')}", flush=True)
                break
            with tr.lock:
                errs = list(tr.errors)
            if time.monotonic() > t_report and errs:
                t_report = time.monotonic() + 5
                recent = np.array(errs[-120:])
                print(f"  sim {errs[-1][0]:6.1f} s  twin vs lab block: "
                      f"{np.median(recent[:, 1]):5.1f} mm, {np.median(recent[:, 2]):4.1f} deg "
                      f"(median of the last {len(recent)} ticks)", flush=True)
            if errs and errs[-1][0] >= args.duration:
                break
            if not errs and time.monotonic() > t_give_up:
                print("demo: no twin state could be paired with the lab's truth; see the logs "
                      f"in {folder}", flush=True)
                break
        for s in subs:
            s.undeclare()
        with tr.lock:
            errs = np.array(tr.errors) if tr.errors else np.zeros((0, 3))
        if len(errs):
            print(f"demo: {len(errs)} ticks compared; median error {np.median(errs[:, 1]):.1f} "
                  f"mm, {np.median(errs[:, 2]):.1f} deg", flush=True)
        if "policy" in procs:
            rc = procs["policy"].poll()
            if rc is not None and rc >= 2:  # refused its checkpoint or the twin (see its log)
                logs["policy"].flush()
                tail = (folder / "policy.log").read_text().strip().splitlines()[-1:]
                print(f"demo: the policy exited ({rc}): {tail[0] if tail else 'no output'}",
                      flush=True)
            _report_goal(session, keys, tr)
        return 0
    finally:
        for name in reversed(list(procs)):
            if procs[name].poll() is None:
                procs[name].send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
        if session is not None:
            session.close()
        for f in logs.values():
            f.close()
        print("demo: stopped", flush=True)


if __name__ == "__main__":
    sys.exit(main())
