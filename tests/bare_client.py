"""A lockstep world written from protocol/README.md alone: zenoh, msgpack and numpy, no realissim.

    python tests/bare_client.py tcp/127.0.0.1:PORT TWIN

Drives a ``twind serve --lockstep LAG --mode offline`` (LAG below one period) as the README
tells a client to: queries ``info`` and ``scene``, paces the twin with one frame per real
camera per state, resets the block by its origin pose, streams a trajectory and sends one
that breaks the Franka limits. Checks what the page promises on the way (exits 1 with the
broken promise) and prints a JSON report of what it measured on its last line.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

V = 1
DTYPES = {"<f4", "<f8", "|u1", "<u2", "<i4", "<i8", "|b1"}


def nd(a) -> dict:
    """An array as the README's ``{"__nd__": true, dtype, shape, data}`` map."""
    a = np.ascontiguousarray(a, dtype="<f8")
    return {"__nd__": True, "dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}


def un_nd(x):
    """Arrays back from their maps (anywhere in a decoded message)."""
    if isinstance(x, dict):
        if x.get("__nd__") is True:
            assert x["dtype"] in DTYPES, x["dtype"]
            return np.frombuffer(x["data"], dtype=x["dtype"]).reshape(x["shape"])
        return {k: un_nd(v) for k, v in x.items()}
    if isinstance(x, list):
        return [un_nd(v) for v in x]
    return x


def decode(payload) -> dict:
    return un_nd(msgpack.unpackb(payload.to_bytes(), raw=False))


def encode(msg: dict) -> bytes:
    return msgpack.packb({"v": V, **msg}, use_bin_type=True)


class Broken(AssertionError):
    """A promise of the README that did not hold."""


def check(ok: bool, what: str) -> None:
    if not ok:
        raise Broken(what)


def quat_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def yaw_of(q) -> float:
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class World:
    def __init__(self, endpoint: str, twin: str):
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        self.s = zenoh.open(cfg)
        self.root = f"rs/{twin}/"
        self.cv = threading.Condition()
        self.states: list[dict] = []
        self.events: list[dict] = []
        self.s.declare_subscriber(self.root + "state", self._on_state)
        self.s.declare_subscriber(self.root + "events", self._on_event)

    def _on_state(self, sample) -> None:
        m = decode(sample.payload)
        with self.cv:
            self.states.append(m)
            self.cv.notify_all()

    def _on_event(self, sample) -> None:
        with self.cv:
            self.events.append(decode(sample.payload))

    def query(self, key: str, msg: dict | None = None) -> dict:
        kw = {} if msg is None else {"payload": encode(msg)}
        for reply in self.s.get(self.root + key, timeout=10.0, **kw):
            check(reply.ok is not None, f"{key}: an error reply")
            return decode(reply.ok.payload)
        raise Broken(f"{key}: no answer")

    def put(self, key: str, msg: dict) -> None:
        self.s.put(self.root + key, encode(msg))

    def wait_state(self, pred, timeout: float = 10.0) -> dict:
        end = time.monotonic() + timeout
        with self.cv:
            while True:
                for m in reversed(self.states):
                    if pred(m):
                        return m
                left = end - time.monotonic()
                if left <= 0:
                    raise Broken(f"no such state within {timeout} s (newest seq "
                                 f"{self.states[-1]['seq'] if self.states else None})")
                self.cv.wait(left)

    def newest(self) -> dict:
        return self.wait_state(lambda m: True)


def main(endpoint: str, twin: str) -> dict:
    w = World(endpoint, twin)
    report: dict = {}
    info = w.query("info")
    check(info["ok"] is True and info["schema"] == V, f"info: {info}")
    check(info["mode"] == "offline" and info["lockstep"] is not None, "a lockstep offline twin")
    rate, lag = float(info["rate"]), float(info["lockstep"])
    check(lag < 1.0 / rate, "this world needs a lag below one period")
    scene = w.query("scene")
    static = scene["static"]
    cams = [c for c in static["cameras"] if c["real"]]
    check(len(cams) > 0, "the scene has real cameras")
    body = static["bodies"][0]
    robot = static["robot"]
    table_z = float(static["ground"]["z"])
    q_min, q_max = np.asarray(robot["q_min"]), np.asarray(robot["q_max"])
    report.update(rate=rate, lag=lag, cameras=[c["name"] for c in cams], body=body["name"])

    frame_seq = [0]

    def frames(sim_time: float) -> None:
        """One frame per real camera showing ``sim_time`` (offline: only the clock matters)."""
        frame_seq[0] += 1
        for c in cams:
            w.put(f"camera/{c['name']}/rgb", {
                "seq": frame_seq[0], "stamp": time.time(), "width": c["width"],
                "height": c["height"], "encoding": "rgb8",
                "data": bytes(c["width"] * c["height"] * 3), "sim_time": sim_time})

    def tick() -> dict:
        """Answer the newest state with a frame set; the state of the next seq."""
        s = w.newest()
        frames(float(s["sim_time"]))
        n = s["seq"]
        return w.wait_state(lambda m: m["seq"] == n + 1)

    # pacing: exactly one tick per frame set, one period of sim time each, and none without
    first = w.newest()
    steps = [tick() for _ in range(20)]
    seqs = [s["seq"] for s in steps]
    check(seqs == list(range(first["seq"] + 1, first["seq"] + 21)), f"one tick a set: {seqs}")
    dts = np.diff([first["sim_time"]] + [s["sim_time"] for s in steps])
    check(np.allclose(dts, 1.0 / rate, atol=1e-9), f"one period a tick: {dts}")
    time.sleep(0.3)
    with w.cv:
        late = [m["seq"] for m in w.states if m["seq"] > seqs[-1]]
        republished = sum(m["seq"] == seqs[-1] for m in w.states)
    check(not late, f"the twin ticked without frames: {late}")
    check(republished >= 5, f"the last state is re-published while waiting ({republished})")
    report.update(ticks_paced=len(seqs), republished_in_300ms=republished)

    # reset: the block's origin at a pose on the table; the next state shows it
    pose = (0.55, 0.05, math.radians(30.0))
    ans = w.query("ctl/reset", {"bodies": {body["name"]: {
        "pos": [pose[0], pose[1], table_z], "quat": quat_yaw(pose[2])}}})
    check(ans["ok"] is True, f"reset refused: {ans.get('reason')}")
    s = tick()
    while s["seq"] <= ans["seq"]:
        s = tick()
    check(s["seq"] == ans["seq"] + 1, f"the first state after the reset is seq + 1 ({s['seq']})")
    b = s["bodies"]
    i = list(b["names"]).index(body["name"])
    err = float(np.linalg.norm(np.asarray(b["pos"][i]) - [pose[0], pose[1], table_z]))
    yaw_err = abs(math.degrees(yaw_of(b["quat"][i]) - pose[2]))
    check(err < 2e-3 and yaw_err < 0.5, f"block at {b['pos'][i]}, yaw {yaw_of(b['quat'][i])}")
    check(float(np.linalg.norm(b["linvel"][i])) < 0.05, "at rest after a reset")
    report.update(reset_pos_err_mm=err * 1e3, reset_yaw_err_deg=yaw_err)

    # a trajectory: joint 1 by +0.1 rad over 0.5 s; the state echoes its id and gets there
    q0 = np.asarray(s["q_des"], float)
    target = np.clip(q0 + np.array([0.1, 0, 0, 0, 0, 0, 0]), q_min, q_max)
    m = 8
    wp = np.zeros((m, 8))
    for k in range(m):
        wp[k, :7] = q0 + (target - q0) * (k + 1) / m
        wp[k, 7] = (k + 1) / m
    w.put("cmd/trajectory", {"waypoints": nd(wp), "horizon": 0.5, "state_seq": s["seq"],
                             "id": "bare-1"})
    run = [tick() for _ in range(int(0.5 * rate) + 30)]
    s = run[-1]
    # it replaces the active one at the start of the next tick, whose target is the q' in
    # force at arrival (the hold); a tick later q' is one period along the first segment
    check(run[0]["traj"]["id"] == "bare-1", f"active from the next tick: {run[0]['traj']}")
    check(np.allclose(run[0]["q_des"], q0, atol=1e-12), "the first tick holds the previous q'")
    want = q0 + (wp[0, :7] - q0) * (1.0 / rate) / (0.5 / m)
    check(np.allclose(run[1]["q_des"], want, atol=1e-9),
          f"q' one period in: {run[1]['q_des']} != {want}")
    end = int(round(0.5 * rate))  # the last waypoint, H after the start: exactly on a tick
    check(np.allclose(run[end]["q_des"], target, atol=1e-9) and
          not np.allclose(run[end - 1]["q_des"], target, atol=1e-6),
          "the last waypoint is reached H after the tick the trajectory started in")
    reached = next(i for i, m_ in enumerate(run) if m_["traj"]["done"])
    report.update(traj_done_after_ticks=reached + 1)
    check(s["traj"]["id"] == "bare-1" and s["traj"]["done"] is True, f"traj {s['traj']}")
    check(np.allclose(s["q_des"], target, atol=1e-9), "q' holds the last waypoint")
    q_err = float(np.abs(np.asarray(s["q"]) - target).max())
    check(q_err < 0.02, f"the arm reached the target within 0.02 rad ({q_err})")
    check(abs(s["traj"]["progress"] - 1.0) < 1e-9, "progress of the last waypoint")
    report.update(traj_q_err_rad=q_err)

    # a trajectory past joint 4's upper limit: rejected with a reason; the twin ticks on
    bad = wp.copy()
    bad[:, 3] = q_max[3] + 0.2
    with w.cv:
        n_events = len(w.events)
    w.put("cmd/trajectory", {"waypoints": nd(bad), "horizon": 0.5, "id": "bare-bad"})
    end = time.monotonic() + 5.0
    rejected = None
    while rejected is None and time.monotonic() < end:
        s = tick()
        with w.cv:
            rejected = next((e for e in w.events[n_events:] if e["kind"] == "rejected"), None)
    check(rejected is not None, "a rejected event for the bad trajectory")
    check("joint" in rejected["reason"] or "waypoints" in rejected["reason"],
          f"the reason names the field: {rejected['reason']!r}")
    for _ in range(3):
        s = tick()
    check(s["traj"]["id"] == "bare-1", "the bad trajectory replaced nothing")
    report.update(rejected_reason=rejected["reason"], last_seq=s["seq"])
    check(not any(k.split(".")[0] == "realissim" for k in sys.modules),
          "this client imported realissim")
    w.s.close()
    return report


if __name__ == "__main__":
    try:
        print(json.dumps(main(sys.argv[1], sys.argv[2])))
    except Broken as e:
        print(f"broken promise: {e}", file=sys.stderr)
        sys.exit(1)
