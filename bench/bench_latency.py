"""End-to-end latencies on loopback, with and without Zenoh shared memory.

* camera → corrected state: the lab (real time) captures frames; the twin corrects
  from them. Per tick, ``sync.cameras[c]`` names the frame whose refinement acts in
  that tick's wrench (``frame_stamp``, its capture stamp; with ``--correction-pipelined``
  the frame of the tick before) and ``age_ms`` its age then. Capture → state is the
  arrival of that tick's ``state`` at the bench's client minus the newest acting frame's
  capture stamp. The twin's own share, frame arrival → state, is measured beside it from
  that frame's arrival at the bench's client (the same machine as the twin): the rest of
  capture → state is the camera's (here the lab's render and publish). (Before the
  eleventh session both used the newest frame at the client instead of the acting one.)
  A frame acts on every tick while it is the camera's freshest, so at 240 Hz with 60 fps
  cameras these two include up to a frame interval of the frame's acting life: they
  say how old the visual information in a state is.
* capture → first corrected state: per frame, the first tick it acts in (its camera's
  ``frame_stamp`` changes to it): how soon a capture moves the twin, the latency the
  < 10 ms target is about. Beside it the twin's share, arrival → first state.
* twin tick → follower: ``robot/q`` stamped at publish, received by the follower
  (``--fake`` backend, ``robot/measured`` at 1 kHz), whose measured message names the
  newest twin seq it had taken: measured stamp − robot/q stamp of that seq (the
  follower's 1 kHz cycle quantizes it by up to 1 ms).

    python bench/bench_latency.py --seconds 10 --out bench/out/latency.json
    python bench/bench_latency.py --device cuda --rate 240 --width 480 --height 270 \
        --configs shm-corr    # the real daemon at 240 Hz with correction on a GPU

Also reported: the rate of ``state`` at the client, the daemon's tick time and
overruns (from ``sync``) over the measured window.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(x: list[float]) -> dict:
    a = np.asarray(x, dtype=np.float64)
    if not len(a):
        return {"n": 0}
    return {"n": len(a), "p50": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "mean": float(a.mean())}


def run(shm: bool, seconds: float, size: tuple[int, int], correction: bool = True,
        device: str = "cpu", rate: float | None = None, lab_fps: float = 30.0,
        lab_renderer: str = "auto", twind_args: Sequence[str] = ()) -> dict:
    """One configuration: twind + lab (real time) + follower --fake, measured for ``seconds``.

    Without correction the twin keeps its 60 Hz on any machine, which is what the
    tick-to-follower path is measured with; the camera path needs the correction.
    """
    from realissim.protocol.keys import Keys
    from realissim.protocol.messages import CameraFrame, RobotMeasured, RobotQ, State, Sync
    from realissim.protocol.session import open_session

    ep = f"tcp/127.0.0.1:{_port()}"
    twin = f"lat{os.getpid()}{int(shm)}"
    keys = Keys(twin)
    py = sys.executable
    flag = [] if shm else ["--no-shm"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    from realissim.clients.lab import headless_gl

    env.setdefault("MUJOCO_GL", headless_gl())
    w, h = size
    from realissim.twind.scene import load_scene, with_real_cameras

    scene = Path(f"/tmp/{twin}.yaml")
    base = load_scene("pusht")
    scene.write_text(with_real_cameras(base.source, w, h))
    log = open(f"/tmp/{twin}.log", "w")
    procs = [subprocess.Popen([py, "-m", "realissim.twind.cli", "serve", "--scene", str(scene),
                               "--listen", ep, "--twin", twin, *flag, "--device", device,
                               *(["--rate", str(rate)] if rate else []),
                               *([] if correction else ["--no-correction"]), *twind_args],
                              stdout=log,
                              stderr=subprocess.STDOUT, env=env)]
    time.sleep(2.0)
    s = open_session("client", connect=[ep], shm=shm)
    stamps: dict[int, float] = {}
    ages, cam_to_state, q_to_follower = [], [], []
    ticks: list[float] = []
    overruns: list[int] = []
    n_states = [0]
    lock = threading.Lock()
    arrived: dict[tuple[str, float], float] = {}  # (camera, capture stamp) -> arrival here
    acting: dict[int, tuple[str, float]] = {}  # tick seq -> its newest acting frame
    state_at: dict[int, float] = {}  # tick seq -> its state's arrival here
    arrival_to_state: list[float] = []
    first_to_state: list[float] = []  # capture -> the first state a frame acts in
    arrival_to_first: list[float] = []
    firsts: dict[int, list[tuple[str, float]]] = {}  # tick seq -> frames first acting in it
    last_acting: dict[str, float] = {}  # camera -> the stamp of its frame acting last tick
    phases: dict[str, list[float]] = {}  # ms per tick phase, every tick
    phases_over: dict[str, list[float]] = {}  # the same for the ticks that overran
    period_ms = 1e3 / (rate or base.physics.rate)

    def on_q(smp):
        m = RobotQ.decode(smp.payload.to_bytes())
        with lock:
            stamps[m.seq] = m.stamp

    def on_frame(smp):
        cam = keys.camera_from_key(str(smp.key_expr))
        f = CameraFrame.decode(smp.payload.to_bytes())
        now = time.time()
        with lock:
            arrived[(cam, f.stamp)] = now

    def on_sync(smp):
        m = Sync.decode(smp.payload.to_bytes())
        with lock:
            ticks.append(m.tick_ms)
            overruns.append(m.overruns)
            late = m.tick_ms > period_ms
            for k, v in m.phases_ms.items():
                phases.setdefault(k, []).append(v)
                if late:
                    phases_over.setdefault(k, []).append(v)
            used = [(c["frame_stamp"], cam) for cam, c in m.cameras.items()
                    if c.get("used") and c.get("frame_stamp") is not None]
            for c in m.cameras.values():
                if c.get("used"):
                    ages.append(c["age_ms"])
            new = [(cam, st) for st, cam in used if last_acting.get(cam) != st]
            last_acting.update({cam: st for st, cam in used})
            if new:
                firsts[m.seq] = new
            if used:
                stamp, cam = max(used)
                acting[m.seq] = (cam, stamp)
                _pair(m.seq)

    def on_state(smp):
        m = State.decode(smp.payload.to_bytes())
        now = time.time()
        with lock:
            n_states[0] += 1
            state_at[m.seq] = now
            _pair(m.seq)
        del m

    def _pair(seq: int) -> None:
        """Once a tick's state and sync are both here: its latencies (under the lock)."""
        if seq not in state_at or seq not in acting:
            return
        now = state_at.pop(seq)
        cam, stamp = acting.pop(seq)
        cam_to_state.append((now - stamp) * 1e3)
        # the twin's share: from that frame's arrival here (the twin's machine)
        if (cam, stamp) in arrived:
            arrival_to_state.append((now - arrived[(cam, stamp)]) * 1e3)
        for cam, stamp in firsts.pop(seq, ()):
            first_to_state.append((now - stamp) * 1e3)
            if (cam, stamp) in arrived:
                arrival_to_first.append((now - arrived[(cam, stamp)]) * 1e3)

    def on_meas(smp):
        m = RobotMeasured.decode(smp.payload.to_bytes())
        with lock:
            t = stamps.get(m.twin_seq)
        if t is not None and m.status == "following":
            q_to_follower.append((m.stamp - t) * 1e3)

    subs = [s.declare_subscriber(keys.robot_q, on_q), s.declare_subscriber(keys.sync, on_sync),
            s.declare_subscriber(keys.camera_rgb_all, on_frame),
            s.declare_subscriber(keys.state, on_state),
            s.declare_subscriber(keys.robot_measured, on_meas)]
    common = ["--connect", ep, "--twin", twin, *flag]
    procs.append(subprocess.Popen([py, "-m", "realissim.clients.lab.main", *common, "--width",
                                   str(w), "--height", str(h), "--no-shadows", "--fps",
                                   f"{lab_fps:g}", "--renderer", lab_renderer],
                                  stdout=log, stderr=subprocess.STDOUT, env=env))
    procs.append(subprocess.Popen([py, "-m", "realissim.clients.follower.main", "--fake",
                                   *common, "--publish-hz", "1000"],
                                  stdout=log, stderr=subprocess.STDOUT, env=env))
    time.sleep(5.0 if device == "cpu" else 25.0)  # start-up (CUDA: kernel builds, capture)
    with lock:
        for a in (ages, cam_to_state, arrival_to_state, first_to_state, arrival_to_first,
                  q_to_follower, ticks, overruns):
            a.clear()
        phases.clear()
        phases_over.clear()
        n_states[0] = 0
    time.sleep(seconds)
    with lock:
        out = {"shm": shm, "correction": correction, "size": f"{w}x{h}", "device": device,
               "rate": rate, "lab_fps": lab_fps, "lab_renderer": lab_renderer,
               "state_rate_hz": n_states[0] / seconds, "tick_ms": _stats(ticks),
               "overruns_in_window": (overruns[-1] - overruns[0]) if overruns else -1,
               "frame_age_at_correction_ms": _stats(ages),
               "capture_to_state_at_client_ms": _stats(cam_to_state),
               "frame_arrival_to_state_at_client_ms": _stats(arrival_to_state),
               "capture_to_first_state_at_client_ms": _stats(first_to_state),
               "frame_arrival_to_first_state_at_client_ms": _stats(arrival_to_first),
               "twin_tick_to_follower_ms": _stats(q_to_follower),
               "phases_ms": {k: _stats(v) for k, v in phases.items()},
               "phases_ms_overran": {k: _stats(v) for k, v in phases_over.items()}}
    for sub in subs:
        sub.undeclare()
    for p in reversed(procs):
        p.terminate()
    for p in procs:
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
    s.close()
    log.close()
    return out


def main() -> None:
    """Command line entry."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=54)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--rate", type=float, default=None, help="tick rate (default: scene)")
    ap.add_argument("--configs", default="shm-corr,shm-nocorr,noshm-corr,noshm-nocorr")
    ap.add_argument("--lab-fps", type=float, default=30.0, help="the lab cameras' frame rate")
    ap.add_argument("--lab-renderer", default="auto", choices=("auto", "opengl", "warp"),
                    help="the lab's renderer (auto: warp where OpenGL does not start)")
    ap.add_argument("--twind-args", default="",
                    help="further twind serve arguments, e.g. '--renders off'")
    ap.add_argument("--out", default="bench/out/latency.json")
    a = ap.parse_args()
    res = [run(c.startswith("shm"), a.seconds, (a.width, a.height), c.endswith("-corr"),
               a.device, a.rate, a.lab_fps, a.lab_renderer, shlex.split(a.twind_args))
           for c in a.configs.split(",")]
    print(f"{'shm':5s} {'corr':5s} {'frame age at correction':>26s} {'capture->state':>18s} "
          f"{'tick->follower':>18s}   (ms, p50 / p99)")
    for r in res:
        print(f"  {r['device']} {r['size']}: state at the client {r['state_rate_hz']:.1f} Hz, "
              f"tick p50 {r['tick_ms'].get('p50', float('nan')):.2f} ms "
              f"p99 {r['tick_ms'].get('p99', float('nan')):.2f} ms, "
              f"{r['overruns_in_window']} overruns in the window")
        cols = [r[k] for k in ("frame_age_at_correction_ms", "capture_to_state_at_client_ms",
                               "twin_tick_to_follower_ms")]
        a2s = r["frame_arrival_to_state_at_client_ms"]
        print(f"  frame arrival -> state (the twin's share): {a2s.get('p50', float('nan')):.2f} / "
              f"{a2s.get('p99', float('nan')):.2f} ms")
        c2f, a2f = (r[k] for k in ("capture_to_first_state_at_client_ms",
                                   "frame_arrival_to_first_state_at_client_ms"))
        print(f"  capture -> first state it acts in: {c2f.get('p50', float('nan')):.2f} / "
              f"{c2f.get('p99', float('nan')):.2f} ms; from arrival (the twin's share) "
              f"{a2f.get('p50', float('nan')):.2f} / {a2f.get('p99', float('nan')):.2f} ms")
        for name, ph in (("every tick", r["phases_ms"]), ("overran", r["phases_ms_overran"])):
            if ph:
                print(f"  phases p50/p99 ms, {name}: " + ", ".join(
                    f"{k} {v.get('p50', float('nan')):.2f}/{v.get('p99', float('nan')):.2f}"
                    for k, v in ph.items()))
        print(f"{str(r['shm']):5s} {str(r['correction']):5s} " + " ".join(
            f"{c.get('p50', float('nan')):>11.2f} / {c.get('p99', float('nan')):6.2f}"
            for c in cols))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
