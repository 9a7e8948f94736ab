"""twind as a real subprocess over real Zenoh on 127.0.0.1: rate, commands, rejection, reset."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from realissim.policy.kinematics import PandaKinematics, polyline
from realissim.protocol import request
from realissim.protocol.codec import decode, encode
from realissim.protocol.keys import SCHEMA_VERSION, Keys
from realissim.protocol.limits import Q_MAX
from realissim.protocol.messages import (
    BodyPose,
    CameraFrame,
    Event,
    ModeRequest,
    ResetRequest,
    State,
    Sync,
    Trajectory,
)
from realissim.protocol.session import open_session
from realissim.twind.renders import CameraJob
from realissim.twind.scene import load_scene, quat_from_yaw, yaw_from_quat
from realissim.twind.server import TwinServer
from realissim.twind.twin import Twin

from .conftest import Collector, free_port

SCENE = load_scene("pusht")


@pytest.fixture(scope="module")
def kin() -> PandaKinematics:
    return PandaKinematics.from_scene(SCENE)


@pytest.fixture()
def twin(daemon):
    """The module's daemon, reset to the scene's initial state, with collectors."""
    d, s = daemon
    ans = request(s, d.keys.ctl_reset, ResetRequest(to_initial=True))
    assert ans["ok"], ans
    states = Collector(s, d.keys.state, State.decode)
    events = Collector(s, d.keys.events, Event.decode)
    yield d, s, states, events
    states.close()
    events.close()


def send_traj(s, d, waypoints: np.ndarray, horizon: float) -> None:
    pub = s.declare_publisher(d.keys.cmd_trajectory)
    pub.put(Trajectory(waypoints, horizon).encode())
    pub.undeclare()


def waypoints_from(q: np.ndarray, progress: np.ndarray | None = None) -> np.ndarray:
    p = np.linspace(0, 1, len(q)) if progress is None else progress
    return np.column_stack([q, p])


def test_state_rate_is_60hz(twin):
    d, s, states, _ = twin
    states.clear()
    time.sleep(3.0)
    items = list(states.items)
    t = np.array([a for a, _ in items])
    window = t[(t >= t[0] + 0.5)]  # skip the first half second
    rate = (len(window) - 1) / (window[-1] - window[0])
    assert abs(rate - 60.0) / 60.0 < 0.05, f"state rate {rate:.2f} Hz"
    seqs = [m.seq for _, m in items]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    sims = np.array([m.sim_time for _, m in items])
    assert np.allclose(np.diff(sims), 1 / 60, atol=1e-6), "sim time must advance 1/60 s per tick"
    sync = Collector(s, d.keys.sync, Sync.decode).wait_for(lambda m: True, 5)
    assert sync.period_ms == pytest.approx(1000 / 60)
    assert {"physics", "publish", "inbox"} <= set(sync.phases_ms)


def test_trajectory_reaches_target(twin, kin):
    d, s, states, _ = twin
    q0 = states.wait_for(lambda m: True).q
    q_goal, err = kin.solve([0.5, 0.1, 0.15], q0)
    assert err < 1e-4
    path = q0 + np.linspace(0, 1, 33)[1:, None] * (q_goal - q0)
    send_traj(s, d, waypoints_from(path), 1.0)
    t_sent = states.latest().sim_time
    m = states.wait_for(lambda m: m.sim_time > t_sent + 1.3, 10)
    assert np.abs(m.q - q_goal).max() < 1e-2, f"q error {np.abs(m.q - q_goal).max():.4f} rad"
    assert np.allclose(m.q_des, q_goal, atol=1e-9)
    assert m.traj_done and m.traj_index == 31 and m.traj_progress == pytest.approx(1.0)


def test_push_moves_block(twin, kin):
    d, s, states, _ = twin
    first = states.wait_for(lambda m: True)
    q0, p0 = first.q, first.bodies.pos[0].copy()
    tip0 = kin.tip(q0)
    # behind the stem's end (y = -0.15), down to the block's mid-height, push 8 cm along +y
    tips = polyline([tip0, [0.55, -0.22, 0.06], [0.55, -0.22, 0.0125], [0.55, -0.07, 0.0125]], 64)
    q = kin.solve_path(tips, q0)
    send_traj(s, d, waypoints_from(q), 4.0)
    t_sent = states.latest().sim_time
    m = states.wait_for(lambda m: m.sim_time > t_sent + 4.8, 15)
    dp = m.bodies.pos[0] - p0
    assert dp[1] > 0.02, f"block moved only {dp.round(4)} m"
    assert abs(m.bodies.pos[0, 2]) < 0.01, "block left the table surface"
    hist = [x for x in states.snapshot() if x.sim_time > t_sent]
    for x in hist:
        assert np.isfinite(x.q).all() and np.isfinite(x.bodies.pos).all()
        assert np.isfinite(x.bodies.quat).all()


def _rejections(events: Collector) -> list[str]:
    return [e.reason for e in events.snapshot() if e.kind == "rejected"]


@pytest.mark.parametrize("payload, expect", [
    (b"\xc1\xff not msgpack", "not valid msgpack"),
    (encode({"v": SCHEMA_VERSION + 7, "waypoints": np.zeros((32, 8)), "horizon": 1.0}),
     "unsupported schema version"),
    (encode({"v": SCHEMA_VERSION, "waypoints": np.zeros((32, 5)), "horizon": 1.0}),
     "shape 32x5"),
    (encode({"v": SCHEMA_VERSION, "waypoints": np.full((32, 8), np.nan), "horizon": 1.0}),
     "NaN"),
    (encode({"v": SCHEMA_VERSION, "horizon": 1.0}), "missing field 'waypoints'"),
    (encode([1, 2, 3]), "payload must be a map"),
    # a version that is an array once escaped validation (a traceback, no event); bools and
    # floats passed as 1
    (encode({"v": np.array([1]), "waypoints": np.zeros((32, 8)), "horizon": 1.0}),
     "'v' must be an integer"),
    (encode({"v": True, "waypoints": np.zeros((32, 8)), "horizon": 1.0}),
     "'v' must be an integer"),
    (encode({"v": 1.0, "waypoints": np.zeros((32, 8)), "horizon": 1.0}),
     "'v' must be an integer"),
])
def test_malformed_trajectory_rejected(twin, payload, expect):
    d, s, states, events = twin
    pub = s.declare_publisher(d.keys.cmd_trajectory)
    pub.put(payload)
    ev = events.wait_for(lambda e: e.kind == "rejected" and expect in e.reason, 5)
    assert ev.source == d.keys.cmd_trajectory
    seq = states.wait_for(lambda m: True).seq
    states.wait_for(lambda m: m.seq > seq + 10, 5)  # still ticking
    pub.undeclare()


def test_out_of_limit_target_rejected_and_ignored(twin):
    d, s, states, events = twin
    q0 = states.wait_for(lambda m: True).q
    bad = np.tile(q0, (32, 1))
    bad[20, 3] = Q_MAX[3] + 0.3  # joint 4 beyond its upper limit
    send_traj(s, d, waypoints_from(bad), 1.0)
    ev = events.wait_for(lambda e: e.kind == "rejected", 5)
    assert "joint 4" in ev.reason and "outside the Franka limit" in ev.reason
    seq = states.wait_for(lambda m: True).seq
    m = states.wait_for(lambda m: m.seq > seq + 60, 5)
    assert np.abs(m.q_des - q0).max() < 1e-6, "a rejected trajectory must not move the robot"


def test_reset_puts_block_and_robot(twin, kin):
    d, s, states, _ = twin
    q_goal, _ = kin.solve([0.45, 0.12, 0.10], SCENE.robot.q_init)
    pos, yaw = np.array([0.62, -0.08, 0.0]), np.deg2rad(30)
    ans = request(s, d.keys.ctl_reset,
                  ResetRequest({"tblock": BodyPose(pos, quat_from_yaw(yaw))}, q_goal))
    assert ans["ok"], ans
    seq = ans["seq"]
    m = states.wait_for(lambda m: m.seq > seq + 30, 5)  # half a second later it stays put
    assert np.abs(m.bodies.pos[0, :2] - pos[:2]).max() < 2e-3
    assert abs(yaw_from_quat(m.bodies.quat[0]) - yaw) < np.deg2rad(0.5)
    assert np.abs(m.q - q_goal).max() < 5e-3


def test_reset_unknown_body_and_bad_mode_rejected(twin):
    d, s, states, events = twin
    ans = request(s, d.keys.ctl_reset,
                  ResetRequest({"nosuch": BodyPose(np.zeros(3), np.array([1.0, 0, 0, 0]))}))
    assert not ans["ok"] and "unknown body 'nosuch'" in ans["reason"]
    ans = request(s, d.keys.ctl_mode, {"mode": "sideways"})
    assert not ans["ok"] and "must be one of ['online', 'offline']" in ans["reason"]
    events.wait_for(lambda e: e.kind == "rejected" and "sideways" in e.reason, 5)
    ans = request(s, d.keys.ctl_mode, ModeRequest("offline"))
    assert ans["ok"] and ans["mode"] == "offline"
    states.wait_for(lambda m: m.mode == "offline", 5)
    assert request(s, d.keys.ctl_mode, ModeRequest("online"))["ok"]
    states.wait_for(lambda m: m.mode == "online", 5)


def test_info_and_scene_queryables(twin):
    d, s, _, _ = twin
    info = request(s, d.keys.info)
    assert info["ok"] and info["scene"] == "pusht" and info["rate"] == 60
    assert info["versions"]["mujoco"] == "3.17.0"
    sc = request(s, d.keys.scene)
    assert sc["hash"] == SCENE.hash and "tblock" in sc["scene_yaml"]
    b = sc["static"]["bodies"][0]
    assert b["name"] == "tblock"
    assert np.asarray(b["spheres"]).shape == (len(SCENE.bodies[0].spheres), 3)


def test_liveliness_token(twin):
    d, s, _, _ = twin
    tokens = [str(r.ok.key_expr) for r in s.liveliness().get(d.keys.alive_all, timeout=3)
              if r.ok is not None]
    mine = [t for t in tokens if t.startswith(f"{d.keys.root}/alive/twind/")]
    assert len(mine) == 1, tokens  # one twind, its token id unique to the process


@pytest.mark.parametrize("pose, why", [
    ({"pos": [0.5, 0.0, 0.0], "quat": [1e200, 1e200, 0.0, 0.0]}, None),  # huge but valid
    ({"pos": [50.0, 0.0, 0.0], "quat": [1, 0, 0, 0]}, "outside the scene"),
    ({"pos": [0.5, 0.0, -3.0], "quat": [1, 0, 0, 0]}, "outside the scene"),
    ({"pos": [0.5, 0.0, 1e300], "quat": [1, 0, 0, 0]}, "outside the scene"),
])
def test_absurd_resets_are_bounded_or_rejected(twin, pose, why):
    d, s, states, events = twin
    seq0 = states.wait_for(lambda m: True).seq
    ans = request(s, d.keys.ctl_reset, {"bodies": {"tblock": pose}})
    if why is None:
        # a quaternion of huge components normalises (no overflow to NaN) and is applied
        assert ans["ok"], ans
        q = np.asarray(ans["body_quat"][0])
        assert np.allclose(q, np.array([1, 1, 0, 0]) / np.sqrt(2), atol=1e-9)
    else:
        assert ans["ok"] is False and why in ans["reason"], ans
    st = states.wait_for(lambda m: m.seq > seq0 + 5)
    assert np.all(np.isfinite(st.bodies.pos)) and np.all(np.isfinite(st.q))
    assert np.all(st.q <= Q_MAX) and abs(st.bodies.pos[0, 0]) < 2.0


def test_second_twind_with_the_same_name_refuses_to_start(daemon):
    from .conftest import Daemon

    d, _ = daemon
    second = Daemon("--connect", d.endpoint, twin=d.twin)  # its own port, linked to the first
    try:
        second.proc.wait(30)
    except Exception:
        second.stop()
        raise AssertionError("the second twind kept running:\n"
                             + second.output()[-2000:]) from None
    assert second.proc.returncode == 3, second.output()[-2000:]
    assert "another twind already serves" in second.output()
    second.stop()


# ---------------------------------------------------------------- renders off the tick
class _StuckViews:
    """A deliberately slow render hook: every render blocks until the test releases it."""

    def __init__(self):
        self.jobs = [CameraJob("top", "render", 10.0), CameraJob("front", "view", 2.0)]
        self.entered, self.release = threading.Event(), threading.Event()
        self.calls: list[str] = []

    def render(self, name, link_pos, link_quat):
        self.calls.append(name)
        self.entered.set()
        assert self.release.wait(120), "the test never released the render"
        return np.full((4, 6, 3), len(self.calls), np.uint8)

    def set_calibration(self, *a):
        return None


def test_slow_renders_never_hold_up_the_tick():
    """Ticks go on while a render is stuck; the newest poses wait in one slot (no queue),
    the slots missed meanwhile are skipped, and the renders come out on their keys."""
    views = _StuckViews()
    twin = Twin(SCENE)
    keys = Keys("slowrender")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session("peer", listen=[endpoint])
    client = open_session("client", connect=[endpoint])
    top = Collector(client, keys.render("top"), CameraFrame.decode)
    front = Collector(client, keys.view("front"), CameraFrame.decode)
    try:
        with TwinServer(twin, session, keys, 60.0, views=views) as srv:
            w = srv.renders
            assert w is not None and [j.name for j in w.jobs] == ["top", "front"]
            srv.publish_initial()
            srv.tick_once()  # "top" is due from sim time 0, "front" from 0.25 s
            assert views.entered.wait(60)
            n = 600  # ten seconds of sim time while that render is stuck
            for _ in range(n):
                srv.tick_once()
                assert w.pending() <= 1  # one slot, however many ticks
            assert twin.seq == n + 1 and w.busy and views.calls == ["top"]
            assert w.stats.replaced >= n - 10  # newer poses replaced older ones
            views.release.set()
            # then the newest poses, each due camera once, the slots missed skipped
            assert top.wait_for(lambda f: f.state_seq == n + 1, 60).width == 6
            assert front.wait_for(lambda f: f.state_seq == n + 1, 60).height == 4
            assert [f.state_seq for f in top.snapshot()] == [1, n + 1]
            assert views.calls == ["top", "top", "front"]
            # slots at 0.1 .. 10.0 s (top) and 0.25 .. 9.75 s (front) passed while stuck
            assert w.stats.skipped == {"top": 99, "front": 19}
            assert srv.info()["renders"]["rendered"] == {"top": 2, "front": 1}
        assert w._thread is None  # the worker stopped with the server
    finally:
        top.close()
        front.close()
        client.close()
        session.close()


def _has_cuda() -> bool:
    import warp as wp

    return wp.get_cuda_device_count() > 0


@pytest.mark.skipif(not _has_cuda(), reason="needs a CUDA device")
def test_the_render_workers_own_cuda_context_draws_what_the_shared_device_draws():
    """On CUDA the worker renders on a second context (streams of its own, never the
    tick's); its images equal those of the tick's device while the tick's device works."""
    from realissim.twind.renders import SceneViews, private_device

    twin = Twin(SCENE)
    obs = twin.state.observe()
    lp, lq = obs.link_pos[0], obs.link_quat[0]
    dev = private_device("cuda:0")
    assert dev != "cuda:0" and private_device("cuda:0") == dev  # one, made once
    shared = SceneViews(SCENE, twin.model.mjm, twin.model.idx, "cuda:0")
    own = SceneViews(SCENE, twin.model.mjm, twin.model.idx, dev)
    out: dict[str, np.ndarray] = {}

    def worker() -> None:
        for j in own.jobs:
            out[j.name] = own.render(j.name, lp, lq)

    th = threading.Thread(target=worker)
    th.start()
    ref = {j.name: shared.render(j.name, lp, lq) for j in shared.jobs}  # meanwhile, here
    th.join(300)
    assert sorted(out) == sorted(ref) == sorted(c.name for c in SCENE.cameras)
    for name, img in ref.items():
        assert img.shape == out[name].shape and img.std() > 5, name  # a scene, not a fill
        assert np.array_equal(img, out[name]), name


def test_twin_views_of_real_cameras_follow_their_calibration():
    """view/<cam> draws a real camera from the scene, then from the pose a grabber's
    camera/<cam>/info gives it; an info of the wrong size is refused with an event."""
    from pathlib import Path

    from realissim.protocol.messages import CameraInfo
    from realissim.twind.renders import SceneViews
    from realissim.twind.scene import parse_scene, with_real_cameras
    from realissim.twind.views import SceneRenderer

    scene = parse_scene(with_real_cameras(SCENE.source, 48, 27), SCENE.path,
                        Path(SCENE.path).parent)
    twin = Twin(scene)
    views = SceneViews(scene, twin.model.mjm, twin.model.idx, view_hz=30.0, virtual=False)
    assert sorted(j.name for j in views.jobs) == ["front", "left", "right"]
    assert all(j.kind == "view" for j in views.jobs)
    front = scene.camera("front")
    moved = front.T.copy()
    moved[:3, 3] += [0.0, 0.15, 0.05]  # 15 cm to the side: the block moves in the image
    obs = twin.state.observe()

    def reference(T):
        import dataclasses

        cam = dataclasses.replace(front, T=T)
        r = SceneRenderer(scene, twin.model.mjm, twin.model.idx, [cam], gaussians=views
                          ._renderers["front"].g)
        return r.render(obs.link_pos[0], obs.link_quat[0])[0]

    before, after = reference(front.T), reference(moved)
    assert np.abs(before.astype(int) - after).mean() > 1  # the move shows
    keys = Keys("calibview")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session("peer", listen=[endpoint])
    client = open_session("client", connect=[endpoint])
    seen = Collector(client, keys.view("front"), CameraFrame.decode)
    events = Collector(client, keys.events, Event.decode)
    try:
        with TwinServer(twin, session, keys, 60.0, views=views) as srv:
            srv.publish_initial()

            def tick_until(pred, what):
                for _ in range(3000):
                    srv.tick_once()
                    if any(pred(f) for f in seen.snapshot()):
                        return
                    time.sleep(0.005)
                raise AssertionError(what)

            def near(img, ref):  # the robot may settle a little: near, not equal
                return np.abs(img.astype(int) - ref).mean() < 0.2 * moved_by

            moved_by = np.abs(before.astype(int) - after).mean()
            tick_until(lambda f: True, "no view/front")
            assert near(seen.snapshot()[0].image(), before)
            pub = client.declare_publisher(keys.camera_info("front"))
            pub.put(CameraInfo(96, 54, front.K, moved).encode())  # wrong size: refused
            pub.put(CameraInfo(48, 27, front.K, moved).encode())
            tick_until(lambda f: near(f.image(), after), "the view never moved")
            pub.undeclare()
            ev = events.wait_for(lambda e: e.kind == "rejected" and "96x54" in e.reason, 30)
            assert "camera/info" in ev.reason
    finally:
        seen.close()
        events.close()
        client.close()
        session.close()


def test_a_control_request_not_taken_in_time_is_withdrawn(monkeypatch):
    """A ctl/reset the tick thread does not take within the control timeout is answered
    'not applied', and it is not applied later either (the answer stays true)."""
    from realissim.protocol.messages import BodyPose, ResetRequest
    from realissim.twind import server as srv_mod

    monkeypatch.setattr(srv_mod, "CONTROL_TIMEOUT_S", 0.05)
    twin = Twin(SCENE)
    keys = Keys("withdrawn")
    session = open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"])
    answers = []

    class Query:  # what _apply_in_tick reads of a zenoh.Query
        key_expr = keys.ctl_reset
        payload = type("P", (), {"to_bytes": staticmethod(ResetRequest(
            {"tblock": BodyPose(np.array([0.62, 0.05, 0.0]), np.array([1.0, 0, 0, 0]))}
        ).encode)})

        def reply(self, key, payload):
            answers.append(decode(payload))

    try:
        with TwinServer(twin, session, keys, 60.0) as srv:
            before = twin.pose()["body_pos"].copy()
            srv._on_reset(Query())  # no tick runs: the request times out
            assert answers and answers[0]["ok"] is False
            assert "not applied" in answers[0]["reason"]
            srv.tick_once()  # the tick thread now drains the inbox: the job must not run
            assert np.abs(twin.pose()["body_pos"][:, :2] - before[:, :2]).max() < 1e-6
    finally:
        session.close()
