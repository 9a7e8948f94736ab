"""Cost of recording on the tick thread, and read-back speed.

Times ``Recorder.write_state`` as the daemon calls it (a ``State`` message, or the
payload it already published), back to back and paced at the tick rate (the writer
thread runs beside it as in the daemon; the first call after a sleep pays cold
caches), with and without camera frames; then
``load_recording`` on the file. Recording is CPU/disk work: ``--device`` is
accepted for uniformity with the other benchmarks and only noted in the results.

    python bench/bench_recording.py --ticks 600
    python bench/bench_recording.py --ticks 3600 --frames --out bench/out/recording.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the synthetic messages of the tests


def run(form: str, ticks: int, frames: bool, rate: float, folder: Path) -> dict:
    """Record ``ticks`` ticks paced at ``rate`` (0: back to back); write_state µs, file stats."""
    from realissim.protocol.recording import load_recording
    from realissim.twind.recording import Recorder
    from realissim.twind.scene import load_scene
    from tests.recording_helpers import synth_frame, synth_state, synth_sync

    scene = load_scene("pusht")
    states = [synth_state(scene, i) for i in range(ticks)]
    payloads = [s.encode() for s in states]
    syncs = [synth_sync(scene, i).encode() for i in range(ticks)]
    cams = [c for c in scene.cameras if c.real]
    img = {c.name: synth_frame(c.name, c.width, c.height, 0) for c in cams}
    path = folder / f"{form}{'-frames' if frames else ''}-{rate:g}.mcap"
    rec = Recorder(path, scene, {"bench": True}, overwrite=True)
    cost, sync_cost = [], []
    t0 = time.perf_counter()
    for i, s in enumerate(states):
        a = time.perf_counter()
        if form == "message":
            rec.write_state(s)
        else:
            rec.write_state(payloads[i], s.sim_time)
        b = time.perf_counter()
        rec.write_sync(syncs[i])
        c = time.perf_counter()
        cost.append((b - a) * 1e6)
        sync_cost.append((c - b) * 1e6)
        if frames and i % 2 == 0:  # 30 Hz per real camera
            for cam in cams:
                rec.write_frame(cam.name, img[cam.name])
        if rate > 0:
            time.sleep(max(0.0, t0 + (i + 1) / rate - time.perf_counter()))
    summary = rec.close(success=True)
    a = time.perf_counter()
    r = load_recording(path)
    load_s = time.perf_counter() - a
    c = np.asarray(cost)
    return {"form": form, "frames": frames, "ticks": ticks, "rate": rate,
            "write_state_us": {"mean": float(c.mean()), "p50": float(np.median(c)),
                               "p99": float(np.percentile(c, 99)), "max": float(c.max())},
            "write_sync_us_p50": float(np.median(sync_cost)), "dropped": summary["dropped"],
            "file_mb": path.stat().st_size / 1e6, "load_s": load_s, "loaded_states": len(r),
            "states_per_s_load": len(r) / load_s}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ticks", type=int, default=600)
    p.add_argument("--rate", type=float, default=60.0, help="tick pacing (Hz)")
    p.add_argument("--frames", action="store_true", help="also 3 cameras x 30 Hz of 480x270 rgb8")
    p.add_argument("--device", default="cpu", help="noted only: recording runs on the CPU")
    p.add_argument("--out", default=str(ROOT / "bench/out/recording.json"))
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for form in ("message", "payload"):
            rows.append(run(form, args.ticks, False, 0.0, Path(d)))
            rows.append(run(form, args.ticks, False, args.rate, Path(d)))
        if args.frames:
            rows.append(run("payload", args.ticks, True, args.rate, Path(d)))
    print(f"{'input':8} {'paced':>6} {'frames':6} {'p50 us':>8} {'p99 us':>8} {'max us':>8} "
          f"{'sync us':>8} {'drop':>5} {'MB':>7} {'load st/s':>10}")
    for r in rows:
        w = r["write_state_us"]
        pace = f"{r['rate']:g}Hz" if r["rate"] else "burst"
        print(f"{r['form']:8} {pace:>6} {str(r['frames']):6} {w['p50']:8.1f} {w['p99']:8.1f} "
              f"{w['max']:8.1f} {r['write_sync_us_p50']:8.1f} {r['dropped']:5d} "
              f"{r['file_mb']:7.2f} {r['states_per_s_load']:10.0f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"bench": "recording", "device": args.device,
                               "host": platform.node(), "cpu": platform.processor(),
                               "date": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
