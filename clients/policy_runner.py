"""``realissim-policy``: drive the twin with a trained flow-matching policy over Zenoh.

    realissim-policy --connect tcp/127.0.0.1:7447 --checkpoint RUN/ckpt-0020000.pt

Subscribes to ``state`` (and, for an image policy, to the twin's ``render/<cam>`` of
its virtual camera, or to the real ``camera/<cam>/rgb`` for ``real``); a worker thread
samples a chunk (1 s of q') from the newest state (and the newest image) and
publishes it on ``cmd/trajectory`` every replanning period (default 0.5 s of sim
time), so the next chunk is ready while the current one still runs and the robot
never waits. Stops when the twin's progress passes the threshold (0.9; with
``--stop-hold S`` once it has stayed above it for S s of sim time), on SIGINT,
or when the twin goes away (no state for ``--twin-timeout`` s); reports on ``events``.
Exit status: 0 progress reached or SIGINT, 1 twin gone / timeout / error, 2 bad
arguments or checkpoint, 3 a checkpoint of another scene than the twin's (or of a
camera the twin does not have).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np
import torch

from realissim.policy.base import STOP_PROGRESS
from realissim.policy.cfm import CheckpointMismatch, Policy
from realissim.protocol.cli import add_common, entry
from realissim.protocol.codec import decode
from realissim.protocol.keys import Keys
from realissim.protocol.messages import (
    CameraFrame,
    Event,
    ProtocolError,
    State,
    Trajectory,
    skip_due,
)
from realissim.protocol.session import add_session_args, session_from_args

log = logging.getLogger("realissim.policy")
ID_PREFIX = "cfm"


@dataclass
class RunnerConfig:
    """How the runner replans and when it stops."""

    period_s: float = 0.5  # sim time between chunks; below the chunk's horizon, so no gap
    stop_progress: float = STOP_PROGRESS
    twin_timeout_s: float = 3.0  # wall time without a state before the twin counts as gone
    max_s: float | None = None  # sim time after the first chunk before giving up
    flow_steps: int | None = None  # None: the checkpoint's
    seed: int = 0
    tick_dt: float = 1.0 / 60.0  # the twin's period, to skip waypoints already due
    image_timeout_s: float = 10.0  # image policies: wall time to wait for the first image
    # the progress must stay above stop_progress this long (sim s) before the runner stops
    # (0: the first state above it, the paper's)
    stop_hold_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0 < self.period_s:
            raise ValueError(f"period {self.period_s} s must be > 0")
        if not 0 < self.stop_progress <= 1:
            raise ValueError(f"stop progress {self.stop_progress} must lie in (0, 1]")
        if not 0 <= self.stop_hold_s <= 60:
            raise ValueError(f"stop hold {self.stop_hold_s} s must lie in [0, 60]")


@dataclass
class RunResult:
    """Why and when the runner stopped, and what it sent."""

    reason: str = ""  # "progress", "stopped", "twin gone", "timeout", "error: ..."
    chunks: int = 0
    progress: float = 0.0  # the highest progress a state of our chunks reported
    latencies_ms: list[float] = field(default_factory=list)
    sent: list[Trajectory] = field(default_factory=list)


class PolicyRunner:
    """Receding-horizon control of one twin by one policy."""

    def __init__(self, session, keys: Keys, policy: Policy, cfg: RunnerConfig | None = None):
        self.session, self.keys, self.policy = session, keys, policy
        self.cfg = cfg or RunnerConfig()
        self.result = RunResult()
        self._cond = threading.Condition()
        self._state: State | None = None
        self._state_wall = 0.0
        self._stop = threading.Event()
        self._rng = np.random.default_rng(self.cfg.seed)
        self._t_start = time.monotonic()
        # ids unique to this run, so a chunk another runner left in the twin is not ours
        self.id_prefix = f"{ID_PREFIX}-{uuid.uuid4().hex[:8]}"
        self._sent_ids: set[str] = set()
        # the highest progress of any state running one of our chunks: checked on every state,
        # since the worker only looks at the newest one and a peak can fall between two looks
        self._peak = 0.0
        # sim time since which every state of our chunks has reported progress above the
        # stop (None: the last one did not), for stop_hold_s; and whether it held long enough
        self._above_since: float | None = None
        self._held = False
        self._image: np.ndarray | None = None
        self.image_key = image_key(keys, policy.cfg.repr, policy.cfg.camera) \
            if policy.cfg.images else None

    def _on_image(self, sample) -> None:
        try:
            img = CameraFrame.decode(sample.payload.to_bytes()).image()
        except ProtocolError as e:
            log.warning("ignoring a bad image: %s", e)
            return
        with self._cond:
            self._image = img
            self._cond.notify_all()

    def _on_state(self, sample) -> None:
        try:
            s = State.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            log.warning("ignoring a bad state: %s", e)
            return
        with self._cond:
            if self._state is None or s.seq >= self._state.seq:
                self._state = s
                self._state_wall = time.monotonic()
            if s.traj_id in self._sent_ids:
                self._peak = max(self._peak, s.traj_progress)
                if s.traj_progress > self.cfg.stop_progress:
                    if self._above_since is None:
                        self._above_since = s.sim_time
                    if s.sim_time - self._above_since >= self.cfg.stop_hold_s - 1e-9:
                        self._held = True
                else:
                    self._above_since = None
            self._cond.notify_all()

    def stop(self) -> None:
        """Ask the runner to stop (thread and signal safe)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    def _event(self, pub, kind: str, reason: str, level: str = "info", **detail) -> None:
        pub.put(Event(kind, reason, source="policy", level=level, detail=detail).encode())

    def _newest(self, newer_than: int, timeout: float) -> State | None:
        """The newest state with seq > ``newer_than``; None on stop or twin timeout."""
        with self._cond:
            while not self._stop.is_set():
                s = self._state
                if s is not None and s.seq > newer_than:
                    return s
                since = self._state_wall if s is not None else self._t_start
                left = since + timeout - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.05))
        return None

    def chunk(self, s: State) -> np.ndarray | None:
        """Waypoints (m, 8) for state ``s`` (and the newest image), clipped to the Franka
        limits; None while an image policy has seen no image yet."""
        seed = int(self._rng.integers(2**31))
        if self.image_key is not None:
            with self._cond:
                img = self._image
            if img is None:
                return None
            return self.policy.act(s.q, s.q_des, seed=seed, steps=self.cfg.flow_steps,
                                   image=img)
        b = s.bodies.names.index(self.policy.cfg.body)
        return self.policy.act(s.q, s.q_des, s.bodies.pos[b], s.bodies.quat[b], seed=seed,
                               steps=self.cfg.flow_steps)

    def run(self) -> RunResult:
        """Block until a stop condition; returns the result."""
        cfg, res = self.cfg, self.result
        self._t_start = time.monotonic()
        sub = self.session.declare_subscriber(self.keys.state, self._on_state)
        isub = (self.session.declare_subscriber(self.image_key, self._on_image)
                if self.image_key is not None else None)
        pub = self.session.declare_publisher(self.keys.cmd_trajectory)
        ev = self.session.declare_publisher(self.keys.events)
        worker = threading.Thread(target=self._loop, args=(pub, ev), name="policy", daemon=True)
        try:
            self._event(ev, "policy", "policy runner started", repr=self.policy.cfg.repr,
                        period_s=cfg.period_s)
            worker.start()
            while worker.is_alive():
                worker.join(0.1)
        finally:
            self._stop.set()
            if worker.ident is not None:
                worker.join(5.0)
            self._event(ev, "policy", f"policy runner stopped: {res.reason}",
                        chunks=res.chunks, progress=res.progress)
            sub.undeclare()
            if isub is not None:
                isub.undeclare()
            pub.undeclare()
            ev.undeclare()
        return res

    def _loop(self, pub, ev) -> None:
        cfg, res = self.cfg, self.result
        m, horizon = self.policy.cfg.chunk, self.policy.cfg.horizon
        last_seq, next_sim, t_first = -1, -np.inf, None
        try:
            while True:
                s = self._newest(last_seq, cfg.twin_timeout_s)
                if s is None:
                    res.reason = "stopped" if self._stop.is_set() else "twin gone"
                    return
                last_seq = s.seq
                with self._cond:
                    res.progress, held = self._peak, self._held
                if held:
                    res.reason = "progress"
                    return
                if t_first is not None and cfg.max_s is not None and \
                        s.sim_time - t_first > cfg.max_s:
                    res.reason = "timeout"
                    return
                if s.sim_time + 1e-9 < next_sim:
                    continue
                t0 = time.perf_counter()
                w = self.chunk(s)
                if w is None:  # an image policy before its first image
                    if time.monotonic() - self._t_start > cfg.image_timeout_s:
                        res.reason = f"no images on {self.image_key}"
                        return
                    continue
                # the twin went on while we sampled: drop the waypoints already due
                with self._cond:
                    now_seq = self._state.seq if self._state is not None else s.seq
                w, span = skip_due(w, horizon, (now_seq - s.seq) * cfg.tick_dt)
                skip = m - len(w)
                traj = Trajectory(w, span, state_seq=s.seq, id=f"{self.id_prefix}-{res.chunks}")
                self._sent_ids.add(traj.id)
                pub.put(traj.encode())
                lat = (time.perf_counter() - t0) * 1e3
                res.chunks += 1
                res.latencies_ms.append(lat)
                res.sent.append(traj)
                t_first = s.sim_time if t_first is None else t_first
                next_sim = s.sim_time + cfg.period_s
                self._event(ev, "policy", f"chunk {res.chunks} from state {s.seq}",
                            level="debug", chunk=traj.id, state_seq=s.seq, skipped=skip,
                            latency_ms=round(lat, 2), progress=float(w[-1, -1]))
        except Exception as e:  # report, don't die silently in a thread
            log.exception("policy worker failed")
            res.reason = f"error: {type(e).__name__}: {e}"
            self._event(ev, "error", f"policy runner failed: {e}", level="error")


def image_key(keys: Keys, repr: str, camera: str) -> str:
    """Where an image policy's images come from: the twin's render, or the real camera."""
    return keys.camera_rgb(camera) if repr == "real" else keys.render(camera)


def twin_scene(session, keys: Keys, timeout: float = 5.0) -> dict | None:
    """The running twin's scene description from its ``scene`` queryable (None: no answer)."""
    for r in session.get(keys.scene, timeout=timeout):
        if r.ok is not None:
            ans = decode(r.ok.payload.to_bytes())
            if isinstance(ans, dict) and ans.get("ok", True):
                return ans
    return None


def twin_scene_hash(session, keys: Keys, timeout: float = 5.0) -> str | None:
    """The running twin's scene hash from its ``scene`` queryable (None if it does not answer)."""
    ans = twin_scene(session, keys, timeout)
    return (str(ans.get("hash", "")) or None) if ans is not None else None


def camera_problem(scene: dict, repr: str, camera: str) -> str | None:
    """Why the twin's scene cannot feed an image policy of ``repr`` on ``camera`` (None: it can)."""
    cams = {str(c.get("name")): c for c in scene.get("cameras", []) if isinstance(c, dict)}
    if camera not in cams:
        return f"the twin's scene has no camera {camera!r} (cameras: {sorted(cams)})"
    real = bool(cams[camera].get("real"))
    if repr == "real" and not real:
        return f"camera {camera!r} is virtual, a 'real' policy needs a real camera"
    if repr != "real" and real:
        return f"camera {camera!r} is a real camera; a {repr!r} policy sees the twin's render"
    return None


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``realissim-policy``."""
    p = argparse.ArgumentParser(prog="realissim-policy", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_session_args(p)
    d = RunnerConfig()
    p.add_argument("--checkpoint", required=True, help="a realissim-train checkpoint")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ...")
    p.add_argument("--period", type=float, default=d.period_s,
                   help="replanning period in s of sim time (below the chunk's horizon)")
    p.add_argument("--stop-progress", type=float, default=d.stop_progress,
                   help="stop once the twin's progress passes this")
    p.add_argument("--stop-hold", type=float, default=d.stop_hold_s, metavar="S",
                   help="stop only once the progress has stayed above --stop-progress for S s "
                   "of sim time (default 0: the first state above it, the paper's)")
    p.add_argument("--twin-timeout", type=float, default=d.twin_timeout_s,
                   help="stop when no state came for this many seconds")
    p.add_argument("--max-s", type=float, default=None, help="give up after this much sim time")
    p.add_argument("--flow-steps", type=int, default=None,
                   help="Euler steps per chunk (default: the checkpoint's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--raw", action="store_true", help="use the raw weights, not the EMA")
    p.add_argument("--progress-noise", action="store_true",
                   help="draw the progress channel's flow start from noise, as in training "
                   "(default: from 0, so the stop does not fire on a lucky draw)")
    p.add_argument("--repr", default=None, help="refuse a checkpoint of another representation")
    p.add_argument("--camera", default=None, help="refuse a checkpoint of another camera")
    p.add_argument("--image-size", default=None, metavar="WxH",
                   help="refuse a checkpoint of another image size")
    p.add_argument("--no-cuda-graphs", action="store_true",
                   help="on a CUDA device, run the flow's steps eagerly instead of replaying "
                   "them as a captured graph")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: a batch of one gains nothing from more, "
                   "and they would compete with a twin on the same machine)")
    return add_common(p)


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point; returns 0 when progress passed the threshold or on SIGINT/SIGTERM."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        cfg = RunnerConfig(args.period, args.stop_progress, args.twin_timeout, args.max_s,
                           args.flow_steps, args.seed, stop_hold_s=args.stop_hold)
        size = None
        if args.image_size:
            from realissim.policy.cfm.images import parse_size

            size = parse_size(args.image_size)
        policy = Policy.from_checkpoint(args.checkpoint, args.device, ema=not args.raw,
                                        repr=args.repr, camera=args.camera, image_size=size,
                                        cuda_graphs=not args.no_cuda_graphs,
                                        progress_noise=args.progress_noise)
    except (ValueError, OSError, CheckpointMismatch) as e:
        print(f"realissim-policy: {e}", file=sys.stderr)
        return 2
    if cfg.period_s >= policy.cfg.horizon:
        print(f"realissim-policy: period {cfg.period_s} s must be below the chunk's horizon "
              f"{policy.cfg.horizon} s, or the robot waits between chunks", file=sys.stderr)
        return 2
    keys = Keys(args.twin)
    session = session_from_args(args)
    try:
        scene = twin_scene(session, keys)
        have = (str(scene.get("hash", "")) or None) if scene is not None else None
        if have is not None and policy.scene_hash and have != policy.scene_hash:
            print(f"realissim-policy: {args.checkpoint} was trained on scene "
                  f"{policy.scene_hash}, the twin runs {have}", file=sys.stderr)
            return 3
        why = (camera_problem(scene, policy.cfg.repr, policy.cfg.camera)
               if scene is not None and policy.cfg.images else None)
        if why is not None:
            print(f"realissim-policy: {args.checkpoint}: {why}", file=sys.stderr)
            return 3
        runner = PolicyRunner(session, keys, policy, cfg)
        # Ctrl-C, or SIGTERM from a launcher or service manager: stop after this chunk
        prev = {s: signal.signal(s, lambda *_: runner.stop())
                for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            res = runner.run()
        finally:
            for s, h in prev.items():
                signal.signal(s, h)
    finally:
        session.close()
    lat = np.array(res.latencies_ms) if res.latencies_ms else np.zeros(1)
    print(f"realissim-policy: {res.reason}: {res.chunks} chunks, progress {res.progress:.2f}, "
          f"latency median {np.median(lat):.1f} ms, max {lat.max():.1f} ms")
    return 0 if res.reason in ("progress", "stopped") else 1


if __name__ == "__main__":
    sys.exit(main())
