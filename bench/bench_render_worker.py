"""Does rendering or frame decoding delay the tick? The real server tick, paced at --rate.

Runs ``TwinServer`` ticks at a fixed rate on a loopback Zenoh router for each case and
reports the tick's own time (p50/p99/max), how late ticks started (p99, overruns) and
what the render worker did:

- ``bare``: no renders, no frames;
- ``inline``: the cameras rendered in the tick when due (how twind rendered before);
- ``worker``: the same cameras on the render worker (virtual ones + views of the real);
- ``decode-jpeg`` / ``decode-rgb8``: no renders; a thread feeds 3 cameras at --fps
  through the ingest path of a Zenoh callback (msgpack decode, JPEG decode, checks);
- ``worker+jpeg``: both.

It also times one frame's ingest on its own, and probes whether ingest holds the GIL
(how late a 1 ms sleep wakes beside it, against a pure-Python loop that does). With
correction off (default) the tick is physics + publish only, the case most sensitive
to interference.

    python bench/bench_render_worker.py --rate 60 --seconds 5 --width 96 --height 54
    python bench/bench_render_worker.py --device cuda --rate 240 --correction --out o.json
"""

from __future__ import annotations

import argparse
import json
import platform
import socket
import threading
import time
from pathlib import Path

import numpy as np


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scene(width: int, height: int, rate: float):
    from realissim.twind.cli import with_real_cameras
    from realissim.twind.scene import load_scene, parse_scene

    sc = load_scene("pusht")
    sc = parse_scene(with_real_cameras(sc.source, width, height), sc.path, Path(sc.path).parent)
    sc.physics.rate = rate
    return sc


def _frames(scene, views, twin) -> dict[str, dict[str, bytes]]:
    """Wire payloads per real camera: the twin's own view, as rgb8 and as JPEG."""
    import cv2

    from realissim.protocol.messages import CameraFrame

    obs = twin.state.observe()
    out: dict[str, dict[str, bytes]] = {}
    for c in scene.cameras:
        if not c.real:
            continue
        img = views.render(c.name, obs.link_pos[0], obs.link_quat[0])
        ok, jpg = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        out[c.name] = {
            "rgb8": CameraFrame.from_image(img, 0, 0.0).encode(),
            "jpeg": CameraFrame(0, 0.0, c.width, c.height, jpg.tobytes(), "jpeg").encode()}
    return out


def ingest_cost(twin, frames: dict[str, dict[str, bytes]], n: int = 50) -> dict:
    """Mean ms of one frame's ingest (wire decode + validate + JPEG decode) per encoding."""
    from realissim.protocol.messages import CameraFrame

    res = {}
    for enc in ("rgb8", "jpeg"):
        cam, payloads = next(iter(frames.items()))
        t0 = time.perf_counter()
        for _ in range(n):
            twin.frames.accept(cam, CameraFrame.decode(payloads[enc]), time.time())
        res[enc] = (time.perf_counter() - t0) / n * 1e3
    return res


def gil_probe(twin, frames: dict[str, dict[str, bytes]], rate: float, n: int = 1500) -> dict:
    """Does ingest hold up other threads? Lateness (ms, p50/p99) of a 1 ms sleep on this
    thread while another ingests one camera's frames at ``rate`` per second, against none
    and against a pure-Python loop (which holds the GIL) as long as one JPEG ingest."""
    from realissim.protocol.messages import CameraFrame

    cam, payloads = next(iter(frames.items()))
    jpeg_s = ingest_cost(twin, frames, 20)["jpeg"] / 1e3

    def ingest(enc: str):
        return lambda: twin.frames.accept(cam, CameraFrame.decode(payloads[enc]), time.time())

    def hold() -> None:
        t = time.perf_counter()
        while time.perf_counter() - t < jpeg_s:
            pass

    out = {}
    for name, fn in (("none", None), ("jpeg", ingest("jpeg")), ("rgb8", ingest("rgb8")),
                     ("python", hold)):
        stop = threading.Event()
        th = None
        if fn is not None:
            def paced(fn=fn, stop=stop) -> None:
                k, t0 = 0, time.perf_counter()
                while not stop.is_set():
                    fn()
                    k += 1
                    stop.wait(max(0.0, t0 + k / rate - time.perf_counter()))
            th = threading.Thread(target=paced, daemon=True)
            th.start()
        late = []
        for _ in range(n):
            t = time.perf_counter()
            time.sleep(0.001)
            late.append((time.perf_counter() - t - 0.001) * 1e3)
        stop.set()
        if th is not None:
            th.join()
        out[name] = [float(np.percentile(late, 50)), float(np.percentile(late, 99))]
    return out


def _feeder(twin, frames, enc: str, fps: float, stop: threading.Event) -> threading.Thread:
    """Feeds every camera at ``fps`` through the ingest a Zenoh callback does."""
    from realissim.protocol.codec import decode, encode
    from realissim.protocol.messages import CameraFrame

    def run() -> None:
        k, t0 = 0, time.perf_counter()
        while not stop.is_set():
            for cam, p in frames.items():
                d = decode(p[enc])
                d["stamp"], d["seq"] = time.time(), k  # fresh, so each one is taken
                twin.frames.accept(cam, CameraFrame.decode(encode(d)), time.time())
            k += 1
            stop.wait(max(0.0, t0 + k / fps - time.perf_counter()))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def run_case(case: str, args, scene, twin, views, frames) -> dict:
    """Tick for ``args.seconds`` at ``args.rate`` in one configuration."""
    from realissim.protocol.keys import Keys
    from realissim.protocol.session import open_session
    from realissim.twind.server import TwinServer

    session = open_session("router", listen=[f"tcp/127.0.0.1:{_port()}"])
    worker = "worker" in case
    server = TwinServer(twin, session, Keys(f"bench{case.replace('+', '')}"), args.rate,
                        device=args.device, views=views if worker else None)
    stop = threading.Event()
    feeder = None
    if "jpeg" in case or "rgb8" in case:
        feeder = _feeder(twin, frames, "jpeg" if "jpeg" in case else "rgb8", args.fps, stop)
    inline_next = {j.name: 0.0 for j in views.jobs}
    tick_ms: list[float] = []
    late_ms: list[float] = []
    period = 1.0 / args.rate
    n = int(args.seconds * args.rate)
    server.open()
    try:
        server.publish_initial()
        t_start = time.perf_counter()
        for i in range(n):
            due = t_start + i * period
            now = time.perf_counter()
            if now < due:
                time.sleep(due - now)
            t0 = time.perf_counter()
            late_ms.append(max(0.0, t0 - due) * 1e3)
            server.tick_once()
            if case == "inline":  # the old way: render what is due, in the tick
                st = twin.sim_time()
                obs = twin.state.observe()
                for j in views.jobs:
                    if st + 1e-9 >= inline_next[j.name]:
                        inline_next[j.name] += 1.0 / j.rate
                        views.render(j.name, obs.link_pos[0], obs.link_quat[0])
            tick_ms.append((time.perf_counter() - t0) * 1e3)
        stats = server.renders.stats.as_dict() if server.renders is not None else None
    finally:
        stop.set()
        if feeder is not None:
            feeder.join(5)
        server.close()
        session.close()
    t = np.asarray(tick_ms)
    late = np.asarray(late_ms)
    return {"case": case, "ticks": n, "tick_p50_ms": float(np.percentile(t, 50)),
            "tick_p99_ms": float(np.percentile(t, 99)), "tick_max_ms": float(t.max()),
            "late_p99_ms": float(np.percentile(late, 99)),
            "overruns": int((t > period * 1e3).sum()), "renders": stats}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--rate", type=float, default=60.0)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=270)
    p.add_argument("--fps", type=float, default=60.0, help="frames per camera per second")
    p.add_argument("--view-hz", type=float, default=2.0)
    p.add_argument("--correction", action="store_true", help="the corrected tick")
    p.add_argument("--cases", default="bare,inline,worker,decode-rgb8,decode-jpeg,worker+jpeg")
    p.add_argument("--out", default=None)
    args = p.parse_args()

    from realissim.twind.renders import SceneViews, private_device
    from realissim.twind.twin import Twin

    scene = _scene(args.width, args.height, args.rate)
    twin = Twin(scene, device=args.device)
    if args.correction:
        from realissim.twind.correction import VisualCorrector, WallClock

        twin.corrector = VisualCorrector(scene, twin.model.mjm, twin.model.idx,
                                         device=args.device, clock=WallClock())
    rdev = private_device(args.device)
    views = SceneViews(scene, twin.model.mjm, twin.model.idx, rdev, view_hz=args.view_hz)
    frames = _frames(scene, views, twin)
    same = None
    if rdev != args.device:  # the worker's own CUDA context must draw what the tick's would
        obs = twin.state.observe()
        lp, lq = obs.link_pos[0], obs.link_quat[0]
        shared = SceneViews(scene, twin.model.mjm, twin.model.idx, args.device,
                            view_hz=args.view_hz)
        mine: dict = {}
        th = threading.Thread(target=lambda: mine.update(
            {j.name: views.render(j.name, lp, lq) for j in views.jobs}))
        th.start()
        ref = {j.name: shared.render(j.name, lp, lq) for j in shared.jobs}
        th.join()
        same = {k: bool(np.array_equal(v, mine[k])) for k, v in ref.items()}
        print(f"renders on {rdev} equal those on {args.device}: {same}", flush=True)
    res = {"host": platform.node(), "device": args.device, "render_device": rdev,
           "rate": args.rate, "size": [args.width, args.height], "fps": args.fps,
           "correction": args.correction, "context_renders_equal": same,
           "ingest_ms": ingest_cost(twin, frames), "cases": []}
    print(f"ingest of one {args.width}x{args.height} frame: "
          + ", ".join(f"{k} {v:.3f} ms" for k, v in res["ingest_ms"].items()), flush=True)
    res["gil_probe_ms"] = gil_probe(twin, frames, args.fps * len(frames))
    print(f"1 ms sleep lateness p50/p99 beside {args.fps * len(frames):g} frames/s of ingest: "
          + ", ".join(f"{k} {v[0]:.3f}/{v[1]:.2f} ms"
                      for k, v in res["gil_probe_ms"].items()), flush=True)
    for case in args.cases.split(","):
        twin.frames.clear()
        r = run_case(case, args, scene, twin, views, frames)
        res["cases"].append(r)
        rend = r["renders"]
        extra = (f", rendered {sum(rend['rendered'].values())} skipped "
                 f"{sum(rend['skipped'].values())}" if rend else "")
        print(f"{case:12s} tick p50 {r['tick_p50_ms']:7.3f} p99 {r['tick_p99_ms']:7.3f} "
              f"max {r['tick_max_ms']:7.2f} ms, start late p99 {r['late_p99_ms']:6.2f} ms, "
              f"overruns {r['overruns']}/{r['ticks']}{extra}", flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
