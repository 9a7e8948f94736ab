"""protocol/README.md is enough: a lockstep world written from it alone drives a real twind."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from .conftest import Daemon

CLIENT = Path(__file__).with_name("bare_client.py")


def test_a_client_from_the_readme_alone_paces_resets_and_drives_the_twin():
    d = Daemon("--mode", "offline", "--lockstep", "0.005", "--real-camera-size", "64", "36")
    s = d.client()
    try:
        d.wait_ready(s)
        # -I: neither the checkout nor PYTHONPATH on sys.path; the client takes zenoh, msgpack
        # and numpy from the environment (and checks that it imported no realissim)
        r = subprocess.run([sys.executable, "-I", str(CLIENT), d.endpoint, d.twin],
                           capture_output=True, text=True, timeout=240)
        assert r.returncode == 0, f"{r.stderr[-3000:]}\n--- twind:\n{d.output()[-2000:]}"
        report = json.loads(r.stdout.strip().splitlines()[-1])
    finally:
        s.close()
        assert d.stop() == 0, d.output()[-3000:]
    assert report["ticks_paced"] == 20 and report["republished_in_300ms"] >= 5
    assert report["reset_pos_err_mm"] < 2.0 and report["reset_yaw_err_deg"] < 0.5
    assert report["traj_q_err_rad"] < 0.02
    # the last waypoint is reached H = 0.5 s after the tick the trajectory started in
    assert abs(report["traj_done_after_ticks"] - 31) <= 1
    assert "joint" in report["rejected_reason"] or "waypoints" in report["rejected_reason"]
    assert len(report["cameras"]) == 3 and report["body"]
    print(report)
