"""Camera grabber benchmark: capture-to-arrival latency and delivered rate over Zenoh.

    python bench/bench_camera.py                                   # 480x270 and 1280x720
    python bench/bench_camera.py --sizes 160x120 --seconds 1       # smoke

For each size x encoding (rgb8, jpeg) x shared memory (on, off), a paced synthetic
camera is published by the real :class:`Grabber` through a Zenoh router to a
subscriber in another process (as twind would be). Latency is arrival wall time
minus the frame's capture stamp (one host, one clock); "dropped" counts frames the
grabber's one-slot handoff replaced, "lost" the ones Zenoh dropped on the way.
``--device`` is recorded only: the grabber runs on the CPU either way.
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


class SyntheticCamera:
    """A paced camera showing a textured image that changes every frame."""

    name = "synthetic"

    def __init__(self, w: int, h: int, fps: float, frames: int):
        self.fps, self.frames = fps, frames
        yy, xx = np.mgrid[0:h, 0:w]
        rng = np.random.default_rng(0)
        base = (128 + 60 * np.sin(xx / 17.0) * np.cos(yy / 23.0)).astype(np.float32)
        self.imgs = [np.clip(np.stack([base + 20 * k, base[::-1] - 10 * k, base], -1)
                             + rng.normal(0, 6, (h, w, 3)), 0, 255).astype(np.uint8)
                     for k in range(8)]
        self.n = 0
        self._next = 0.0

    def open(self) -> None:
        self._next = time.monotonic()

    def read(self):
        from realissim.clients.camera.base import EndOfStream

        if self.n >= self.frames:
            raise EndOfStream("done")
        now = time.monotonic()
        if self._next > now:
            time.sleep(self._next - now)
        self._next = max(self._next, now) + 1.0 / self.fps
        img = self.imgs[self.n % len(self.imgs)]
        self.n += 1
        return img, time.time()

    def intrinsics(self):
        return None

    def close(self) -> None:
        pass


def subscribe(key: str, endpoint: str, seconds: float, shm: bool) -> None:
    """Child process: collect (arrival - stamp) per frame and print JSON."""
    from realissim.protocol.messages import CameraFrame
    from realissim.protocol.session import open_session

    s = open_session("client", connect=[endpoint], shm=shm)
    lat: list[float] = []
    seqs: list[int] = []

    def cb(sample) -> None:
        t = time.time()
        f = CameraFrame.decode(sample.payload.to_bytes())
        lat.append(t - f.stamp)
        seqs.append(f.seq)

    sub = s.declare_subscriber(key, cb)
    print("ready", flush=True)
    time.sleep(seconds)
    sub.undeclare()
    s.close()
    print(json.dumps({"lat": lat, "seqs": seqs}), flush=True)


def run_case(endpoint: str, w: int, h: int, encoding: str, shm: bool, fps: float,
             seconds: float) -> dict:
    from realissim.clients.camera.publisher import CameraWire, Grabber, GrabberConfig
    from realissim.protocol.keys import Keys
    from realissim.protocol.session import open_session

    keys = Keys(f"bench{os.getpid()}")
    name = f"c{w}x{h}{encoding}{int(shm)}"
    frames = int(fps * seconds)
    child = subprocess.Popen([sys.executable, __file__, "--_subscribe", keys.camera_rgb(name),
                              endpoint, str(seconds + 2.0), "1" if shm else "0"],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    s = open_session("client", connect=[endpoint], shm=shm)
    wire = CameraWire(s, keys, [name])
    deadline = time.monotonic() + 5
    while not wire.has_subscribers() and time.monotonic() < deadline:
        time.sleep(0.01)
    cam = SyntheticCamera(w, h, fps, frames)
    g = Grabber(cam, wire, GrabberConfig(name, encoding=encoding, log_period_s=60.0)).start()
    t0 = time.monotonic()
    g.done.wait(seconds * 3 + 5)
    wall = time.monotonic() - t0
    st = g.stop()
    wire.close()
    s.close()
    out, _ = child.communicate(timeout=seconds + 30)
    res = json.loads(out.strip().splitlines()[-1])
    lat = np.array(res["lat"]) * 1e3
    payload = w * h * 3 if encoding == "rgb8" else None
    return {"size": f"{w}x{h}", "encoding": encoding, "shm": shm, "fps_in": fps,
            "captured": st.captured, "published": st.published, "dropped": st.dropped,
            "received": len(lat), "lost": st.published - len(lat),
            "fps_out": len(lat) / wall if wall > 0 else 0.0,
            "lat_ms_p50": float(np.median(lat)) if len(lat) else float("nan"),
            "lat_ms_p95": float(np.percentile(lat, 95)) if len(lat) else float("nan"),
            "encode_ms": 1e3 * st.encode_s_sum / max(1, st.published),
            "put_ms_mean": 1e3 * st.put_s_sum / max(1, st.published),
            "put_ms_max": 1e3 * st.put_s_max, "rgb8_bytes": payload}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_subscribe"]:
        subscribe(argv[1], argv[2], float(argv[3]), argv[4] == "1")
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                    help="recorded only: the grabber runs on the CPU")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "camera.json"))
    ap.add_argument("--sizes", default="480x270,1280x720")
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--seconds", type=float, default=2.0, help="per case")
    args = ap.parse_args(argv)
    try:
        sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
        if any(len(s) != 2 or min(s) < 8 for s in sizes):
            raise ValueError
    except ValueError:
        ap.error(f"--sizes must look like 480x270,1280x720, got {args.sizes!r}")
    if not (args.fps > 0 and args.seconds > 0):
        ap.error("--fps and --seconds must be > 0")

    from realissim.protocol.session import open_session

    logging.basicConfig(level=logging.ERROR)  # the grabber's "no calibration" warnings
    with socket.socket() as sock:  # a free loopback port
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    router = open_session("router", listen=[endpoint])
    rows = []
    try:
        for w, h in sizes:
            for enc in ("rgb8", "jpeg"):
                for shm in (True, False):
                    rows.append(run_case(endpoint, w, h, enc, shm, args.fps, args.seconds))
    finally:
        router.close()
    print(f"camera grabber -> router -> subscriber process, {args.fps:g} fps, "
          f"{args.seconds:g} s per case")
    print(f"{'size':>9} {'enc':>4} {'shm':>3} {'fps out':>7} {'drop':>4} {'lost':>4} "
          f"{'p50 ms':>7} {'p95 ms':>7} {'enc ms':>6} {'put ms':>6}")
    for r in rows:
        print(f"{r['size']:>9} {r['encoding']:>4} {'on' if r['shm'] else 'off':>3} "
              f"{r['fps_out']:7.1f} {r['dropped']:4d} {r['lost']:4d} {r['lat_ms_p50']:7.2f} "
              f"{r['lat_ms_p95']:7.2f} {r['encode_ms']:6.2f} {r['put_ms_mean']:6.2f}")
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "commit": _commit(),
            "device": args.device, "host": platform.node(), "cpus": os.cpu_count(),
            "python": sys.version.split()[0], "fps": args.fps, "seconds": args.seconds}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
