"""realissim-viz: replay a recording and a live twin into .rrd files, serve on loopback only."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun.chunk as rrc

from realissim.clients.viz import ENTITIES, LINKS, PandaModel, entity
from realissim.protocol.codec import decode, encode
from realissim.protocol.keys import Keys
from realissim.protocol.messages import CameraFrame, Event, reply
from realissim.protocol.recording import load_recording
from realissim.protocol.session import open_session
from realissim.twind.describe import describe_scene
from realissim.twind.recording import Recorder
from realissim.twind.scene import load_scene
from tests.conftest import free_port
from tests.recording_helpers import (
    synth_event,
    synth_frame,
    synth_measured,
    synth_state,
    synth_sync,
    synth_trajectory,
)

VIZ = [sys.executable, "-m", "realissim.clients.viz"]


@pytest.fixture(scope="module", autouse=True)
def _no_analytics():
    # the rerun CLI collects usage data unless told not to (it only writes its config)
    subprocess.run(["rerun", "analytics", "disable"], capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def scene():
    return load_scene("pusht")


def rrd_entities(path: Path) -> set[str]:
    """Entity paths present in an .rrd, without the leading slash."""
    return {c.entity_path.lstrip("/") for c in rrc.RrdReader(str(path)).stream()}


def rrd_column(path: Path, ent: str, column: str) -> dict[int, list]:
    """sim_time (ns) -> value of ``column`` for every temporal row of ``ent``."""
    out: dict[int, list] = {}
    for c in rrc.RrdReader(str(path)).stream():
        if c.entity_path.lstrip("/") != ent or c.is_static:
            continue
        rb = c.to_record_batch()
        if column not in rb.schema.names or "sim_time" not in rb.schema.names:
            continue
        ts = rb.column("sim_time").cast(pa.int64()).to_pylist()
        for t, v in zip(ts, rb.column(column).to_pylist()):
            if v is not None:
                out[t] = v
    return out


def expected_entities(scene, cams_real: list[str], cams_twin: list[str]) -> set[str]:
    """What a dashboard of this scene must hold once states, syncs and frames came in."""
    body = scene.bodies[0].name
    want = {entity("table"), entity("robot"), entity("ee"), entity("pusher", link="panda_hand"),
            entity("body", body=body), entity("body_spheres", body=body),
            entity("goal", body=body), entity("goal_spheres", body=body),
            entity("wrench_arrow", body=body), entity("wrench_force", body=body),
            entity("wrench_torque", body=body), entity("tick_ms"), entity("overruns"),
            entity("tracking_error"), entity("progress"), entity("joint_q"), entity("events"),
            entity("scene_yaml")}
    want |= {entity("link", link=link) for link in LINKS}
    want |= {entity("link_mesh", link=link) for link in LINKS}
    want |= {entity("camera_3d", cam=c.name) for c in scene.cameras}
    for cam in cams_real:
        want |= {entity("camera_real", cam=cam), entity("camera_overlay", cam=cam),
                 entity("photometric_error", cam=cam)}
    want |= {entity("camera_twin", cam=cam) for cam in cams_twin}
    return want


def _run_viz(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*VIZ, *args], capture_output=True, text=True, timeout=timeout)


def test_entity_table_is_well_formed():
    assert len(set(ENTITIES.values())) == len(ENTITIES)
    assert entity("camera_real", cam="front") == "camera/front/real"
    assert entity("camera_twin", cam="front") == "camera/front/twin"
    assert all(p.startswith(("world/", "camera/", "metrics/", "events", "scene/"))
               for p in ENTITIES.values())


def test_dashboard_fk_matches_the_twin_model(scene):
    """Pinocchio link poses equal the twin's MuJoCo model for random joint positions."""
    import mujoco

    from realissim.protocol.limits import Q_MAX, Q_MIN
    from realissim.twind.physics.model import build_model

    m, idx = build_model(scene)
    d = mujoco.MjData(m)
    pm = PandaModel()
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(Q_MIN, Q_MAX)
        d.qpos[idx.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        poses = pm.poses(q)
        for link in LINKS:
            b = idx.link_ids[link]
            # the twin's base sits at the world origin in pusht, so base frame == world
            assert np.allclose(poses[link][0], d.xpos[b], atol=1e-9), link
            assert np.allclose(poses[link][1], d.xmat[b].reshape(3, 3), atol=1e-9), link


def _write_demo(path: Path, scene, n: int) -> list:
    states = [synth_state(scene, i) for i in range(n)]
    with Recorder(path, scene, {"operator": "viz-test"}) as rec:
        for i, s in enumerate(states):
            rec.write_state(s)
            rec.write_sync(synth_sync(scene, i))
            if i % 20 == 0:
                rec.write_command(synth_trajectory(scene, i))
                rec.write("robot/measured", synth_measured(scene, i))
                rec.write("events", synth_event(i))
            if i % 10 == 0:
                for c in scene.cameras:
                    w, h = c.width // 4, c.height // 4
                    if c.real:
                        rec.write_frame(c.name, synth_frame(c.name, w, h, i))
                    rec.write_frame(c.name, synth_frame(c.name + "twin", w, h, i), render=True)
    return states


def test_replay_recording_to_rrd(tmp_path, scene):
    n = 90
    mcap, rrd = tmp_path / "demo.mcap", tmp_path / "demo.rrd"
    states = _write_demo(mcap, scene, n)
    p = _run_viz("--from", str(mcap), "--save", str(rrd), "--image-hz", "0")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "0 rejected" in p.stdout
    # progress on stderr (not a terminal: whole lines), ending at the whole file
    last = p.stderr.strip().splitlines()[-1]
    logged = p.stdout.split("logged ")[1].split(" messages")[0]
    assert "demo.mcap" in last and "100%" in last and f" {logged} messages" in last, last
    v = subprocess.run(["rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True,
                       timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr

    real = [c.name for c in scene.cameras if c.real]
    want = expected_entities(scene, real, [c.name for c in scene.cameras])
    want.add(entity("plan"))
    have = rrd_entities(rrd)
    assert want <= have, sorted(want - have)

    # the content is the recording's: body poses per state, hand pose = FK(q)
    body = rrd_column(rrd, entity("body", body="tblock"), "Transform3D:translation")
    times = [round(s.sim_time * 1e9) for s in states]
    assert len(body) == n
    for s, t in zip(states, times):
        assert np.allclose(body[t], s.bodies.pos[0], atol=1e-6)
    hand = rrd_column(rrd, entity("link", link="panda_hand"), "Transform3D:translation")
    pm = PandaModel()
    for k in (0, n // 2, n - 1):
        assert np.allclose(hand[times[k]], pm.poses(states[k].q)["panda_hand"][0], atol=1e-6)
    progress = rrd_column(rrd, entity("progress"), "Scalars:scalars")
    assert [progress[t][0] for t in times[:5]] == pytest.approx([s.traj_progress
                                                                 for s in states[:5]])
    overlays = rrd_column(rrd, entity("camera_overlay", cam="front"), "Image:buffer")
    assert len(overlays) == len(range(0, n, 10))


def test_live_twin_to_rrd(tmp_path, scene):
    """A real Zenoh router plays the daemon: scene queryable plus 60 Hz topics."""
    port = free_port()
    twin = "viztest"
    keys = Keys(twin)
    rrd = tmp_path / "live.rrd"
    session = open_session("router", listen=[f"tcp/127.0.0.1:{port}"])
    payload = reply(True, **describe_scene(scene).to_fields())
    queries = []

    def on_query(q) -> None:
        queries.append(1)
        q.reply(keys.scene, payload)

    qbl = session.declare_queryable(keys.scene, on_query)
    proc = subprocess.Popen([*VIZ, "--connect", f"tcp/127.0.0.1:{port}", "--twin", twin,
                             "--save", str(rrd), "--duration", "5", "--image-hz", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()

    def publish() -> None:
        i = 0
        t0 = time.monotonic()
        while not stop.is_set() and proc.poll() is None:
            s = synth_state(scene, i)
            session.put(keys.state, s.encode())
            session.put(keys.sync, synth_sync(scene, i).encode())
            if i % 10 == 0:
                img = synth_frame("front", 120, 68, i).image()
                session.put(keys.camera_rgb("front"),
                            CameraFrame.from_image(img, i, s.wall_time).encode())
                session.put(keys.render("front"), CameraFrame.from_image(
                    255 - img, i, s.wall_time, sim_time=s.sim_time).encode())
                session.put(keys.robot_measured, synth_measured(scene, i).encode())
                session.put(keys.events, synth_event(i).encode())
            if i % 60 == 5:  # malformed input must be shown, not crash the dashboard
                session.put(keys.state, b"\xc1 not msgpack")
                session.put(keys.state, encode({"v": 99, "seq": 1}))
            i += 1
            time.sleep(max(0.0, t0 + i / 60 - time.monotonic()))

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        out, err = proc.communicate(timeout=90)
    finally:
        stop.set()
        th.join(5)
        if proc.poll() is None:
            proc.kill()
        qbl.undeclare()
        session.close()
    assert proc.returncode == 0, err[-3000:]
    assert "got the scene" in out and queries
    rejected = int(out.split("(")[-1].split(" rejected")[0])
    assert rejected >= 2, out
    v = subprocess.run(["rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True,
                       timeout=120)
    assert v.returncode == 0, v.stdout + v.stderr
    want = expected_entities(scene, ["front"], ["front"])
    have = rrd_entities(rrd)
    assert want <= have, sorted(want - have)
    ticks = rrd_column(rrd, entity("tick_ms"), "Scalars:scalars")
    assert len(ticks) > 60  # more than a second of 60 Hz sync reached the dashboard


def test_serves_on_loopback_only(tmp_path, scene):
    mcap = tmp_path / "s.mcap"
    _write_demo(mcap, scene, 10)
    port = free_port()
    proc = subprocess.Popen([*VIZ, "--from", str(mcap), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "serving the replay" in line:
                break
        assert any("rerun+http://127.0.0.1:" in x for x in lines), lines
        listen = [ln.split() for ln in Path("/proc/net/tcp").read_text().splitlines()[1:]]
        ours = [f[1] for f in listen if f[3] == "0A" and f[1].endswith(f":{port:04X}")]
        assert ours == [f"0100007F:{port:04X}"], ours  # 127.0.0.1, never 0.0.0.0
        six = Path("/proc/net/tcp6").read_text() if Path("/proc/net/tcp6").exists() else ""
        assert f":{port:04X} " not in six
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_bad_input_fails_with_a_clear_error(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not mcap")
    p = _run_viz("--from", str(junk), "--save", str(tmp_path / "x.rrd"))
    assert p.returncode == 2 and "junk.mcap" in p.stderr and "not a readable MCAP" in p.stderr
    p = _run_viz("--from", str(tmp_path / "missing.mcap"))
    assert p.returncode == 2 and "no such file" in p.stderr
    p = _run_viz("--from", str(junk), "--port", "70000")
    assert p.returncode == 2 and "--port" in p.stderr


def test_dashboard_does_not_import_the_physics(tmp_path, scene):
    mcap = tmp_path / "p.mcap"
    _write_demo(mcap, scene, 5)
    code = textwrap.dedent(f"""
        import sys
        import rerun as rr
        from realissim.clients.viz import Dashboard, PandaModel, replay
        rec = rr.RecordingStream("t")
        rec.set_sinks(rr.FileSink({str(tmp_path / "p.rrd")!r}))
        n = replay({str(mcap)!r}, Dashboard(rec, PandaModel()))
        bad = [m for m in sys.modules if m in ("mujoco", "warp", "mujoco_warp")
               or m.startswith("realissim.twind.physics")]
        print(n, bad)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    n, bad = p.stdout.strip().split(" ", 1)
    assert int(n) > 5 and bad == "[]"
    assert len(load_recording(mcap)) == 5


def test_dashboard_survives_malformed_messages(tmp_path, scene):
    """Every topic fed garbage: counted as rejected and noted, nothing raises."""
    import rerun as rr

    from realissim.clients.viz import Dashboard

    rec = rr.RecordingStream("t")
    rec.set_sinks(rr.FileSink(str(tmp_path / "bad.rrd")))
    dash = Dashboard(rec, PandaModel())
    topics = ["state", "sync", "cmd/trajectory", "robot/measured", "events", "render/front",
              "camera/front/rgb", "camera/front/info", "scene/description", "scene/static",
              "scene/source"]
    garbage = [b"", b"\xc1", encode([1, 2, 3]), encode({"v": 1}), encode({"v": 7, "seq": 0})]
    for topic in topics:
        for g in garbage:
            dash.on_message(topic, g)
    good = decode(describe_scene(scene).encode())["static"]
    bad_statics = [{**good, "bodies": [{"name": "x"}]},
                   {**good, "cameras": [{"name": "c", "K": "bad"}]},
                   {**good, "ground": {"size": "abc"}},
                   {**good, "cameras": [{"name": "c", "K": np.eye(2), "T": np.eye(4),
                                         "width": 4, "height": 4}]},
                   {"ground": {}}]
    for st in bad_statics:
        dash.on_message("scene/static", encode(st))  # recordings from before the description
        dash.on_message("scene/description", encode({"v": 1, "name": "n", "hash": "h",
                                                      "static": st}))
    # a valid state after all that still gets through
    dash.on_message("state", synth_state(scene, 0).encode(), 0.0)
    assert dash.counts.get("state") == 1
    # scene/source holds only text: any map is fine there, so two of its five pass
    assert dash.rejected == len(topics) * len(garbage) - 2 + 2 * len(bad_statics)
    dash.on_message("scene/static", encode(good))
    assert dash.rejected == len(topics) * len(garbage) - 2 + 2 * len(bad_statics)
    dash.on_message("scene/description", describe_scene(scene).encode())
    assert dash.rejected == len(topics) * len(garbage) - 2 + 2 * len(bad_statics)
    assert dash.scene is not None and dash.scene.body("tblock").goal is not None
    rec.flush()


def _hostile(scene) -> list[tuple[str, bytes]]:
    """Messages that validate but carry absurd values: times far beyond any clock."""
    st = synth_state(scene, 3).to_wire()
    out = []
    for stamp in (1e300, -1e300, 1e18, 5e-324):
        out.append(("events", Event("info", "hostile", stamp=stamp).encode()))
        out.append(("state", encode({"v": 1, **st, "sim_time": stamp, "wall_time": stamp})))
        sync = synth_sync(scene, 3).to_wire()
        out.append(("sync", encode({"v": 1, **sync, "stamp": stamp, "tick_ms": stamp})))
        f = synth_frame("front", 8, 6, 1).to_wire()
        out.append(("camera/front/rgb", encode({"v": 1, **f, "stamp": stamp, "sim_time": stamp})))
        out.append(("robot/measured", encode({"v": 1, **synth_measured(scene, 1).to_wire(),
                                              "stamp": stamp, "tracking_error": stamp})))
    out.append(("events", encode({"v": 1, "kind": "x" * 100_000, "reason": "r",
                                  "stamp": 1e300, "detail": {"a": [1e300] * 10}})))
    return out


def test_dashboard_survives_hostile_values(tmp_path, scene):
    """Issue 12 item 8: an events message stamped 1e300 killed realissim-viz (OverflowError)."""
    import rerun as rr

    from realissim.clients.viz import Dashboard

    rec = rr.RecordingStream("t")
    rec.set_sinks(rr.FileSink(str(tmp_path / "hostile.rrd")))
    dash = Dashboard(rec, PandaModel())
    dash.on_message("scene/description", describe_scene(scene).encode())
    dash.on_message("state", synth_state(scene, 0).encode())
    for topic, payload in _hostile(scene):
        dash.on_message(topic, payload)  # must not raise
    assert dash.rejected >= 4  # the absurd sim_times are refused, not logged at 1e300
    before = dash.counts.get("state", 0)
    dash.on_message("state", synth_state(scene, 5).encode())
    assert dash.counts["state"] == before + 1 and dash.sim_time == synth_state(scene, 5).sim_time
    rec.flush()


def rrd_static(path: Path, ent: str, column: str) -> list:
    """Values of ``column`` in the static rows of ``ent``."""
    out = []
    for c in rrc.RrdReader(str(path)).stream():
        if c.entity_path.lstrip("/") != ent or not c.is_static:
            continue
        rb = c.to_record_batch()
        if column in rb.schema.names:
            out += [v for v in rb.column(column).to_pylist() if v is not None]
    return out


def test_live_dashboard_of_a_real_twin_draws_goal_and_base(tmp_path, daemon, scene):
    """A real twind and a live realissim-viz: the goal markers and the robot base are logged,
    and hostile events/states on the keys it reads do not stop it."""
    d, session = daemon
    rrd = tmp_path / "twin.rrd"
    proc = subprocess.Popen([*VIZ, "--connect", d.endpoint, "--twin", d.twin, "--save", str(rrd),
                             "--duration", "12", "--image-hz", "0", "--state-hz", "10"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # wait until the viz is subscribed and has the scene before sending hostile input
        deadline = time.monotonic() + 60
        lines = []
        while time.monotonic() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            lines.append(line)
            if "got the scene" in line:
                break
        assert any("got the scene" in x for x in lines), lines
        for topic, payload in _hostile(scene):
            key = {"events": d.keys.events, "state": d.keys.state, "sync": d.keys.sync,
                   "camera/front/rgb": f"{d.keys.root}/viz-only/none",
                   "robot/measured": d.keys.robot_measured}[topic]
            session.put(key, payload)
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    out = "".join(lines) + out
    rejected = int(out.split("(")[-1].split(" rejected")[0])
    assert rejected >= 4, out  # the hostile states were seen and refused
    goal = scene.body("tblock").goal
    g = rrd_static(rrd, entity("goal", body="tblock"), "Transform3D:translation")
    assert g and np.allclose(g[0], goal.pos), g
    assert rrd_static(rrd, entity("goal_spheres", body="tblock"), "Points3D:positions")
    base = rrd_static(rrd, entity("robot"), "Transform3D:translation")
    assert base and np.allclose(base[0], scene.robot.base.pos), base
    # the twin's own states kept coming in after the hostile ones
    body = rrd_column(rrd, entity("body", body="tblock"), "Transform3D:translation")
    assert len(body) > 20
    assert max(body) > 1e9 * 3  # sim time went on past 3 s: logging never stopped


def test_live_dashboard_overlays_the_twin_on_a_real_camera(tmp_path):
    """Issue 13 item 4: a real twind renders its view of a real camera on its render worker;
    with a camera publishing that camera's frames, the live dashboard's .rrd holds the
    twin image, the overlay and the frame in the camera's 3-D frustum."""
    from tests.conftest import Daemon

    w, h = 96, 54
    d = Daemon("--renders", "on", "--real-camera-size", str(w), str(h), "--view-hz", "4",
               "--no-correction")
    session = d.client()
    rrd = tmp_path / "overlay.rrd"
    stop = threading.Event()
    blue = np.zeros((h, w, 3), np.uint8)
    blue[..., 2] = 255  # the "real" camera sees blue only: red in the twin image is the twin's

    def camera() -> None:  # the camera publisher
        i = 0
        while not stop.is_set():
            session.put(d.keys.camera_rgb("front"),
                        CameraFrame.from_image(blue, i, time.time()).encode())
            i += 1
            stop.wait(0.1)

    try:
        d.wait_ready(session)
        cam = threading.Thread(target=camera, daemon=True)
        cam.start()
        p = _run_viz("--connect", d.endpoint, "--twin", d.twin, "--save", str(rrd),
                     "--duration", "10", "--image-hz", "0")
    finally:
        stop.set()
        session.close()
        rc = d.stop()
    assert p.returncode == 0, p.stderr[-3000:]
    assert rc == 0, d.output()[-3000:]
    have = rrd_entities(rrd)
    for ent in (entity("camera_twin", cam="front"), entity("camera_overlay", cam="front"),
                entity("camera_3d_image", cam="front"), entity("camera_twin", cam="top")):
        assert ent in have, (ent, sorted(have))
    twin = rrd_column(rrd, entity("camera_twin", cam="front"), "Image:buffer")
    overlay = rrd_column(rrd, entity("camera_overlay", cam="front"), "Image:buffer")
    assert len(twin) >= 3 and len(overlay) >= 3, (len(twin), len(overlay))
    img = np.asarray(twin[max(twin)], np.uint8).reshape(h, w, 3)
    red = (img[..., 0] > 140) & (img[..., 1] < 110) & (img[..., 2] < 110)
    assert red.sum() >= 10, red.sum()  # the T-block, drawn by the twin from its state
    t = max(overlay)
    mix = np.asarray(overlay[t], np.uint8).reshape(h, w, 3).astype(int)
    if t in twin:  # the blend of the twin image and the blue frame, half each
        want = (np.asarray(twin[t], np.uint8).reshape(h, w, 3).astype(int) + blue) // 2
        assert np.abs(mix - want).max() <= 1
    assert mix[..., 2].min() >= 127  # every pixel half blue
