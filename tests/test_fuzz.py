"""Structure-aware fuzzing of a real twind over Zenoh: no input stops or slows the twin.

10^4 mutated messages over every input key and queryable (valid messages with fields
dropped, retyped, resized, made non-finite, huge or nested, and raw garbage), then:
no traceback and no failed tick in twind's log, every query answered, the state rate
at least 0.9x what it was before, memory growth bounded.
"""

from __future__ import annotations

import random
import time

import numpy as np

from realissim.protocol import request
from realissim.protocol.codec import encode
from realissim.protocol.keys import SCHEMA_VERSION
from realissim.protocol.messages import (
    CameraFrame,
    CameraInfo,
    RobotMeasured,
    State,
    Trajectory,
)
from realissim.twind.scene import load_scene

from .conftest import Collector, Daemon

SCENE = load_scene("pusht")
N_MESSAGES = 10_000
N_QUERIES = 150


def _valid(kind: str, rng: random.Random) -> dict:
    q0 = SCENE.robot.q_init
    if kind == "trajectory":
        w = np.column_stack([np.tile(q0, (8, 1)), np.linspace(0, 1, 8)])
        return Trajectory(w, 1.0).to_wire()
    if kind == "frame":
        return CameraFrame.from_image(np.zeros((6, 8, 3), np.uint8), 1, time.time()).to_wire()
    if kind == "info":
        cam = SCENE.camera("front")
        return CameraInfo(cam.width, cam.height, cam.K, cam.T).to_wire()
    if kind == "measured":
        q = np.asarray(q0) + rng.uniform(-0.3, 0.3)
        return RobotMeasured(1, time.time(), q, np.zeros(7), "following", 0.0,
                             rng.randrange(0, 100)).to_wire()
    if kind == "reset":
        return {"bodies": {"tblock": {"pos": [0.55, 0.0, 0.0], "quat": [1.0, 0, 0, 0]}},
                "q": list(q0), "to_initial": False}
    if kind == "mode":
        return {"mode": rng.choice(["online", "offline"])}
    if kind == "record":
        return {"action": rng.choice(["start", "stop", "status"]),
                "path": rng.choice(["", "f.mcap", "../x.mcap", "/etc/x.mcap", "sub"])}
    return {}


ODD = [None, True, False, 0, 1, -1, 2**63 - 1, -(2**63), 2**64, 1.5, float("nan"),
       float("inf"), -float("inf"), 1e300, "", "x" * 1000, b"\x00" * 16, [], [1], [[1, 2]],
       {}, {"a": 1}, {"__nd__": True, "dtype": "<f8", "shape": [3], "data": b"\x00"},
       {"__nd__": True, "dtype": "<f8", "shape": [10**9], "data": b""},
       {"__nd__": True, "dtype": "weird", "shape": [1], "data": b"\x00" * 8}]


def _mutate(d: dict, rng: random.Random) -> dict:
    d = dict(d)
    for _ in range(rng.randint(1, 3)):
        op = rng.random()
        keys = list(d)
        if op < 0.25 and keys:
            d.pop(rng.choice(keys))
        elif op < 0.6 and keys:
            d[rng.choice(keys)] = rng.choice(ODD)
        elif op < 0.7:
            d[rng.choice(["extra", "v", "seq", "stamp"])] = rng.choice(ODD)
        elif op < 0.8 and keys:
            k = rng.choice(keys)
            v = d[k]
            if isinstance(v, np.ndarray):
                d[k] = np.resize(v, tuple(rng.randint(0, 5) for _ in range(v.ndim))) \
                    if rng.random() < 0.5 else np.full(v.shape, rng.choice([np.nan, 1e300]))
        elif op < 0.9:
            nest: dict = {}
            cur = nest
            for _ in range(rng.randint(10, 60)):
                cur["n"] = {}
                cur = cur["n"]
            d[rng.choice(keys or ["x"])] = nest
        else:
            d["v"] = rng.choice([SCHEMA_VERSION, SCHEMA_VERSION + 1, True, 1.0, [1], "1"])
    return d


def _payload(kind: str, rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.1:
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))
    if r < 0.15:
        good = encode({"v": SCHEMA_VERSION, **_valid(kind, rng)})
        return good[: rng.randint(0, len(good))]
    d = {"v": SCHEMA_VERSION, **_valid(kind, rng)}
    try:
        return encode(_mutate(d, rng))
    except Exception:  # not encodable (e.g. an int beyond 64 bits): raw bytes instead
        return b"\xc1" + bytes(rng.getrandbits(8) for _ in range(8))


def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def _rate(states: Collector, seconds: float) -> float:
    states.clear()
    time.sleep(seconds)
    got = {m.seq for m in states.snapshot()}
    return len(got) / seconds


def test_fuzzed_input_never_stops_or_slows_the_twin(tmp_path):
    rng = random.Random(20261215)
    d = Daemon("--record-dir", str(tmp_path / "rec"))
    s = d.client()
    try:
        d.wait_ready(s)
        states = Collector(s, d.keys.state, State.decode)
        before = _rate(states, 2.0)
        rss0 = _rss_kb(d.proc.pid)
        keys = {"trajectory": d.keys.cmd_trajectory, "frame": d.keys.camera_rgb("front"),
                "info": d.keys.camera_info("front"), "measured": d.keys.robot_measured}
        pubs = {k: s.declare_publisher(v) for k, v in keys.items()}
        odd_pub = s.declare_publisher(d.keys.camera_rgb("nosuchcam"))
        for i in range(N_MESSAGES):
            kind = rng.choice(list(keys))
            (odd_pub if i % 50 == 0 else pubs[kind]).put(_payload(kind, rng))
            if i % 200 == 0:
                time.sleep(0.01)  # a flood, but one the router can deliver, not drop
        unanswered = []
        queries = {"reset": d.keys.ctl_reset, "mode": d.keys.ctl_mode,
                   "record": d.keys.ctl_record, "scene": d.keys.scene, "info": d.keys.info}
        for _ in range(N_QUERIES):
            kind = rng.choice(list(queries))
            payload = None if kind in ("scene", "info") and rng.random() < 0.5 \
                else _payload(kind, rng)
            got = False
            for r in s.get(queries[kind], payload=payload, timeout=5.0):
                got = r.ok is not None
            if not got:
                unanswered.append(kind)
        assert not unanswered, f"queries without an answer: {unanswered}"
        # back to a known mode: the state rate compares like with like
        assert request(s, d.keys.ctl_mode, {"mode": "online"})["ok"]
        time.sleep(1.0)
        after = _rate(states, 2.0)
        rss1 = _rss_kb(d.proc.pid)
        states.close()
        for p in [*pubs.values(), odd_pub]:
            p.undeclare()
    finally:
        s.close()
        rc = d.stop()
    log = d.output()
    assert rc == 0, log[-3000:]
    assert "Traceback" not in log, log[log.index("Traceback") - 500:][:3000]
    assert "tick failed" not in log and "command failed" not in log
    assert after >= 0.9 * before, f"state rate {before:.1f} Hz before, {after:.1f} Hz after"
    assert rss1 - rss0 < 150_000, f"RSS grew by {(rss1 - rss0) / 1e3:.0f} MB"
    rec = tmp_path / "rec"
    outside = [p for p in tmp_path.rglob("*") if p.is_file() and rec not in p.parents]
    assert not outside, outside
