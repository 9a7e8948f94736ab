"""Fuzz throughput: how many malformed messages per second a 60 Hz twind absorbs, and its memory.

Starts `twind serve` on a loopback port, measures the state rate, floods the input keys
with structure-aware mutated messages (tests/test_fuzz.py's generator) in rounds of
increasing rate, and reports per round: messages/s sent, state rate at the client, and
twind's RSS; then RSS after ``--total`` messages.

    python bench/bench_fuzz.py --total 1000000
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from realissim.protocol.messages import State  # noqa: E402
from tests.conftest import Collector, Daemon  # noqa: E402
from tests.test_fuzz import _payload, _rss_kb  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark and print a table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--total", type=int, default=100_000, help="messages in the RSS run")
    ap.add_argument("--rates", default="1000,5000,20000,0", help="target msg/s per round (0: "
                    "as fast as possible)")
    ap.add_argument("--round-s", type=float, default=3.0)
    ap.add_argument("--out", default="bench/out/fuzz.json")
    a = ap.parse_args(argv)
    rng = random.Random(1)
    pool = [(k, _payload(k, rng)) for k in ("trajectory", "frame", "info") for _ in range(2000)]
    d = Daemon()
    s = d.client()
    rows = []
    try:
        d.wait_ready(s)
        states = Collector(s, d.keys.state, State.decode)
        keys = {"trajectory": d.keys.cmd_trajectory, "frame": d.keys.camera_rgb("front"),
                "info": d.keys.camera_info("front")}
        pubs = {k: s.declare_publisher(v) for k, v in keys.items()}

        def rate(seconds: float) -> float:
            states.clear()
            time.sleep(seconds)
            return len({m.seq for m in states.snapshot()}) / seconds

        base = rate(2.0)
        rss0 = _rss_kb(d.proc.pid)
        for target in (float(r) for r in a.rates.split(",")):
            states.clear()
            t0, n = time.perf_counter(), 0
            while time.perf_counter() - t0 < a.round_s:
                k, p = pool[n % len(pool)]
                pubs[k].put(p)
                n += 1
                if target > 0:
                    ahead = n / target - (time.perf_counter() - t0)
                    if ahead > 0:
                        time.sleep(ahead)
            dt = time.perf_counter() - t0
            got = len({m.seq for m in states.snapshot()}) / dt
            rows.append({"target_msgs_s": target, "sent_msgs_s": n / dt, "state_hz": got,
                         "rss_mb": _rss_kb(d.proc.pid) / 1e3})
        t0 = time.perf_counter()
        for n in range(a.total):
            k, p = pool[n % len(pool)]
            pubs[k].put(p)
        total_s = time.perf_counter() - t0
        time.sleep(1.0)
        after = rate(2.0)
        rss1 = _rss_kb(d.proc.pid)
    finally:
        s.close()
        d.stop()
    print(f"state rate before {base:.1f} Hz; RSS {rss0 / 1e3:.0f} MB")
    print(f"{'target msg/s':>13}{'sent msg/s':>12}{'state Hz':>10}{'RSS MB':>8}")
    for r in rows:
        print(f"{r['target_msgs_s'] or 'max':>13}{r['sent_msgs_s']:>12.0f}{r['state_hz']:>10.1f}"
              f"{r['rss_mb']:>8.0f}")
    print(f"{a.total} messages in {total_s:.1f} s ({a.total / total_s:.0f}/s): state rate after "
          f"{after:.1f} Hz, RSS {rss1 / 1e3:.0f} MB (+{(rss1 - rss0) / 1e3:.0f} MB)")
    res = {"bench": "fuzz", "base_state_hz": base, "rounds": rows, "total": a.total,
           "total_s": total_s, "after_state_hz": after, "rss0_mb": rss0 / 1e3,
           "rss1_mb": rss1 / 1e3}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
