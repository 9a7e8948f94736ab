"""MCAP recording: round trip through Recorder and load_recording, crash safety, bad input."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from realissim.protocol.codec import encode
from realissim.protocol.messages import State
from realissim.protocol.recording import (
    ScanInfo,
    iter_messages,
    load_folder,
    load_recording,
)
from realissim.protocol.scene import SceneDescription
from realissim.twind.describe import describe_scene
from realissim.twind.recording import (
    Recorder,
    RecordingError,
    new_recording_path,
)
from realissim.twind.scene import load_scene
from tests.recording_helpers import (
    RATE,
    synth_event,
    synth_frame,
    synth_measured,
    synth_state,
    synth_sync,
    synth_trajectory,
)

TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def scene():
    return load_scene("pusht")


def _record(path: Path, scene, n: int, frames_every: int = 0, **kw) -> list[State]:
    """Write n ticks; states go in as messages, wire dicts and encoded payloads in turn."""
    states = [synth_state(scene, i) for i in range(n)]
    rec = Recorder(path, scene, {"operator": "pytest", "task": "pusht"}, **kw)
    for i, s in enumerate(states):
        form = i % 3
        if form == 0:
            assert rec.write_state(s)
        elif form == 1:
            assert rec.write_state({"v": 1, **s.to_wire()})
        else:
            assert rec.write_state(s.encode(), s.sim_time)
        assert rec.write_sync(synth_sync(scene, i))
        if i % 30 == 0:
            assert rec.write_command(synth_trajectory(scene, i))
            assert rec.write("robot/measured", synth_measured(scene, i))
            assert rec.write("events", synth_event(i))
            assert rec.write("camera/front/info", {"width": 480, "height": 270})
        if frames_every and i % frames_every == 0:
            for c in scene.cameras:
                if c.real:
                    assert rec.write_frame(c.name, synth_frame(c.name, c.width, c.height, i))
                assert rec.write_frame(c.name, synth_frame(c.name + "r", c.width, c.height, i,
                                                           sim_time=s.sim_time), render=True)
    summary = rec.close(success=True, note="pushed it home")
    assert summary["error"] is None and summary["dropped"] == 0 and summary["states"] == n
    return states


def test_round_trip_arrays_equal(tmp_path, scene):
    n = 150
    path = tmp_path / "demo.mcap"
    rng = np.random.default_rng(0)
    gauss = {"means": rng.normal(size=(50, 3)), "opacities": rng.uniform(size=50).astype("<f4"),
             "body": np.zeros(50, "<i4")}
    states = _record(path, scene, n, frames_every=20, gaussians=gauss)
    r = load_recording(path)
    assert all(np.array_equal(r.gaussians[k], v) and r.gaussians[k].dtype == v.dtype
               for k, v in gauss.items())

    assert r.complete and r.error == "" and r.invalid == 0 and len(r) == n
    assert np.array_equal(r.t, [s.sim_time for s in states])
    assert np.array_equal(r.seq, np.arange(n))
    assert np.array_equal(r.wall_time, [s.wall_time for s in states])
    assert list(r.mode) == [s.mode for s in states]
    for name in ("q", "qd", "q_des", "ee_pos"):
        assert np.array_equal(getattr(r, name), np.stack([getattr(s, name) for s in states])), name
    assert r.body_names == [b.name for b in scene.bodies]
    assert np.array_equal(r.body_pos, np.stack([s.bodies.pos for s in states]))
    assert np.array_equal(r.body_quat, np.stack([s.bodies.quat for s in states]))
    assert np.array_equal(r.body_linvel, np.stack([s.bodies.linvel for s in states]))
    assert np.array_equal(r.body_angvel, np.stack([s.bodies.angvel for s in states]))
    assert np.array_equal(r.traj_progress, [s.traj_progress for s in states])
    assert np.array_equal(r.traj_index, [s.traj_index for s in states])
    assert np.array_equal(r.traj_done, [s.traj_done for s in states])
    assert list(r.traj_id) == [s.traj_id for s in states]

    # one 60 Hz run covering every tick
    assert len(r.runs) == 1 and r.runs[0].ticks == n
    assert r.runs[0].duration == pytest.approx((n - 1) / RATE)

    # scene, static, metadata
    assert r.scene_yaml == scene.source and r.scene_hash == scene.hash
    assert isinstance(r.scene, SceneDescription) and r.scene.hash == scene.hash
    assert r.scene.encode() == describe_scene(scene).encode()  # the description, byte for byte
    assert [b.name for b in r.scene.bodies] == [b.name for b in scene.bodies]
    assert np.array_equal(r.scene.bodies[0].spheres, scene.bodies[0].spheres)
    assert np.array_equal(r.scene.bodies[0].goal.pos, scene.bodies[0].goal.pos)
    assert np.array_equal(r.scene.cameras[0].K, scene.cameras[0].K)
    assert r.rate == scene.physics.rate
    assert r.metadata["operator"] == "pytest" and r.metadata["scene_hash"] == scene.hash
    assert r.success is True and r.metadata["note"] == "pushed it home"
    assert r.metadata["start_pose"]["q"] == pytest.approx(states[0].q.tolist())

    # commands and sync
    assert [c.traj.id for c in r.commands] == [f"traj-{i}" for i in range(0, n, 30)]
    want = synth_trajectory(scene, 30).waypoints
    assert np.array_equal(r.commands[1].traj.waypoints, want)
    assert r.commands[1].t == pytest.approx(states[30].sim_time)
    assert np.array_equal(r.sync.seq, np.arange(n))
    assert np.array_equal(r.sync.tick_ms, [synth_sync(scene, i).tick_ms for i in range(n)])
    assert np.array_equal(r.sync.wrenches["tblock"][:, 5], 0.01 * np.arange(n))
    assert np.array_equal(r.sync.cameras["front"]["loss"], 0.1 + 0.001 * np.arange(n))

    # frames: lazily read, pixel-exact, at the right sim time
    real = [c for c in scene.cameras if c.real]
    assert sorted(r.frames) == sorted(c.name for c in real)
    assert sorted(r.renders) == sorted(c.name for c in scene.cameras)
    front = r.frames["front"]
    assert len(front) == len(range(0, n, 20))
    assert np.array_equal(front.image(3), synth_frame("front", 480, 270, 60).image())
    assert front.t[3] == pytest.approx(states[60].sim_time)
    assert front.nearest(states[61].sim_time) == 3
    assert np.array_equal(r.renders["wrist"].image(1), synth_frame("wristr", 160, 120, 20).image())

    # other topics stay reachable through iter_messages
    topics = {m.topic for m in iter_messages(path)}
    assert {"robot/measured", "events", "scene/description", "meta/end",
            "camera/front/info"} <= topics


def test_truncated_files_keep_every_complete_chunk(tmp_path, scene):
    path = tmp_path / "full.mcap"
    # small chunks so that a cut lands between many of them
    states = _record(path, scene, 240, chunk_size=4096)
    data = path.read_bytes()
    seen = []
    for frac in (0.2, 0.45, 0.7):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        r = load_recording(cut)
        assert not r.complete and r.error
        k = len(r)
        assert 0 < k < 240
        seen.append(k)
        # a prefix of what was written, bit for bit
        assert np.array_equal(r.q, np.stack([s.q for s in states[:k]]))
        assert np.array_equal(r.seq, np.arange(k))
        assert r.success is None  # the end metadata was lost with the tail
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    # cut inside the trailing magic: every record is whole, all states are there
    cut = tmp_path / "tail.mcap"
    cut.write_bytes(data[:-3])
    r = load_recording(cut)
    assert len(r) == 240 and r.success is True and r.error


def test_sigkill_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(TESTS.parent)!r})
        from tests.recording_helpers import synth_state, synth_sync
        from realissim.twind.recording import Recorder
        from realissim.twind.scene import load_scene
        scene = load_scene("pusht")
        states = [synth_state(scene, i) for i in range(60 * 30)]
        # a 1 MiB chunk holds ~15 s of ticks: only the timed flush can save 4 s of them
        rec = Recorder({str(path)!r}, scene, {{"operator": "killed"}}, flush_s=0.5,
                       chunk_size=1 << 20)
        print("ready", flush=True)
        t0 = time.monotonic()
        for i, s in enumerate(states):
            rec.write_state(s.encode(), s.sim_time)
            rec.write_sync(synth_sync(scene, i))
            time.sleep(max(0.0, t0 + (i + 1) / 60 - time.monotonic()))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(5.0)
        assert proc.poll() is None, "the recorder exited before it was killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL

    r = load_recording(path)
    assert not r.complete  # no footer: the writer never finished
    assert r.metadata["operator"] == "killed" and r.scene.name == "pusht"
    best = r.longest_run()
    assert best is not None and best.duration >= 4.0, r.runs
    dt = np.diff(r.t[best.start:best.stop])
    assert np.allclose(dt, 1 / RATE, atol=1e-9)
    assert len(r.sync.seq) >= 4 * RATE


def test_flushes_while_recording(tmp_path, scene):
    """What was written more than flush_s ago is on disk before close (crash-safe)."""
    path = tmp_path / "open.mcap"
    rec = Recorder(path, scene, flush_s=0.2)
    for i in range(30):
        rec.write_state(synth_state(scene, i))
    time.sleep(0.8)
    r = load_recording(path)  # the file is still open for writing
    assert not r.complete and len(r) == 30
    st = rec.status()
    assert st["states"] == 30 and st["recording"] and st["bytes"] > 0
    rec.close()
    assert load_recording(path).complete


def test_full_queue_drops_instead_of_blocking(tmp_path, scene):
    rec = Recorder(tmp_path / "q.mcap", scene, max_queue_bytes=64 * 1024)
    big = synth_frame("front", 480, 270, 0)  # 389 KB: can never fit the queue
    assert not rec.write_frame("front", big)
    assert rec.write_state(synth_state(scene, 0))
    summary = rec.close()
    assert summary["dropped"] == 1 and summary["states"] == 1
    assert not rec.write_state(synth_state(scene, 1))  # closed: refused, not raised
    assert rec.close() is summary  # idempotent


def test_bad_input_is_named(tmp_path, scene):
    p = tmp_path / "x.mcap"
    Recorder(p, scene).close()
    with pytest.raises(RecordingError, match="exists"):
        Recorder(p, scene)
    with pytest.raises(RecordingError, match="metadata keys"):
        Recorder(tmp_path / "y.mcap", scene, {1: "a"})
    with pytest.raises(RecordingError, match="cannot encode"):
        Recorder(tmp_path / "y.mcap", scene, {"obj": object()})
    with pytest.raises(RecordingError, match="compression"):
        Recorder(tmp_path / "y.mcap", scene, compression="rar")
    (tmp_path / "afile").write_text("")
    with pytest.raises(RecordingError, match="cannot create"):
        Recorder(tmp_path / "afile" / "sub.mcap", scene)
    rec = Recorder(tmp_path / "z.mcap", scene)
    with pytest.raises(RecordingError, match="expected a message"):
        rec.write_state(42)
    with pytest.raises(RecordingError, match="sim_time"):
        rec.write_state(b"\x81\xa1v\x01")  # a payload without sim_time and no log_time
    with pytest.raises(RecordingError, match="topic"):
        rec.write("../etc", {"a": 1})
    with pytest.raises(ValueError, match="camera"):
        rec.write_frame("bad/name", synth_frame("front", 4, 4, 0))
    with pytest.raises(RecordingError, match="success"):
        rec.close(success="yes")
    rec.close()

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(RecordingError, match="junk.mcap.*not a readable MCAP"):
        load_recording(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="empty.mcap.*not an MCAP"):
        load_recording(empty)
    with pytest.raises(RecordingError, match="no such recording"):
        load_recording(tmp_path / "missing.mcap")
    with pytest.raises(RecordingError, match="empty.mcap"):  # the first bad file, by name
        load_folder(tmp_path)
    good = load_folder(tmp_path, skip_errors=True)
    assert sorted(r.path.name for r in good) == ["x.mcap", "z.mcap"]
    info = ScanInfo()
    list(iter_messages(tmp_path / "x.mcap", info=info))
    assert info.complete and info.valid_bytes == info.file_bytes


def test_new_recording_path_is_fresh(tmp_path):
    a = new_recording_path(tmp_path / "demos")
    a.write_bytes(b"")
    b = new_recording_path(tmp_path / "demos")
    assert a != b and a.parent == b.parent and b.suffix == ".mcap"


def _legacy_static(scene) -> dict:
    """The ``scene/static`` map recorders wrote before ``scene/description`` (old layout)."""
    def pose(p):
        return {"pos": np.asarray(p.pos), "quat": np.asarray(p.quat)}
    rb = scene.robot
    return {
        "name": scene.name, "hash": scene.hash, "rate": float(scene.physics.rate),
        "substeps": int(scene.physics.substeps),
        "ground": {"z": float(scene.ground.z), "size": np.asarray(scene.ground.size),
                   "color": np.asarray(scene.ground.color),
                   "friction": float(scene.ground.friction)},
        "bodies": [{"name": b.name, "spheres": np.asarray(b.spheres),
                    "radii": np.full(len(b.spheres), float(b.radius)), "radius": float(b.radius),
                    "mass": float(b.mass), "com": np.asarray(b.com), "color": np.asarray(b.color),
                    "visual_forces": bool(b.visual_forces), "shape": dict(b.shape),
                    "init": pose(b.init), "goal": pose(b.goal) if b.goal else None}
                   for b in scene.bodies],
        "robot": {"model": rb.model, "joints": [f"panda_joint{i}" for i in range(1, 8)],
                  "base": pose(rb.base), "q_init": np.asarray(rb.q_init),
                  "kp": np.asarray(rb.kp), "kv": np.asarray(rb.kv), "color": np.asarray(rb.color),
                  "tool": {"link": rb.tool.link, "radius": float(rb.tool.radius),
                           "length": float(rb.tool.length), "offset": float(rb.tool.offset)}},
        "cameras": [{"name": c.name, "real": bool(c.real), "width": int(c.width),
                     "height": int(c.height), "K": np.asarray(c.K), "T": np.asarray(c.T),
                     "attach": c.attach, "rate": float(c.rate)} for c in scene.cameras],
    }


def _write_legacy(path: Path, scene, static: dict, states: list[State]) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="realissim", library="old")
        sid = w.register_schema("realissim.Message", "", b"")
        ch = {t: w.register_channel(t, "msgpack", sid)
              for t in ("meta/start", "scene/source", "scene/static", "state")}
        w.add_message(ch["meta/start"], 0, encode({"v": 1, "rate": 60.0}), 0)
        w.add_message(ch["scene/source"], 0, encode({"v": 1, "yaml": scene.source,
                                                      "hash": scene.hash}), 0)
        w.add_message(ch["scene/static"], 0, encode({"v": 1, **static}), 0)
        for s in states:
            w.add_message(ch["state"], int(s.sim_time * 1e9), s.encode(), 0)
        w.finish()


def test_recordings_from_before_the_scene_description_still_load(tmp_path, scene):
    states = [synth_state(scene, i) for i in range(10)]
    old = tmp_path / "old.mcap"
    _write_legacy(old, scene, _legacy_static(scene), states)
    r = load_recording(old)
    assert r.complete and len(r) == 10
    want = describe_scene(scene)
    assert r.scene.name == want.name and r.scene.hash == want.hash
    assert r.scene_yaml == scene.source
    assert r.scene.robot.tool.tip_offset == pytest.approx(scene.robot.tool.tip_offset)
    assert np.array_equal(r.scene.robot.q_min, want.robot.q_min)
    assert np.array_equal(r.scene.bodies[0].com, want.bodies[0].com)
    assert np.array_equal(r.scene.bodies[0].goal.quat, want.bodies[0].goal.quat)
    assert r.scene.cameras[0].K.tolist() == want.cameras[0].K.tolist()

    broken = _legacy_static(scene)
    del broken["robot"]
    bad = tmp_path / "broken.mcap"
    _write_legacy(bad, scene, broken, states)
    with pytest.raises(RecordingError, match="broken.mcap.*scene/static.*robot"):
        load_recording(bad)


def _write_format1(path: Path, scene, states: list[State], frames: list) -> None:
    """A file as the recorder wrote it before issue 13: msgpack channels, log time = sim time."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="realissim", library="realissim/old")
        ch: dict[str, int] = {}

        def put(topic: str, payload: bytes, t: float) -> None:
            if topic not in ch:
                sid = w.register_schema(f"realissim.{topic}", "", b"")
                ch[topic] = w.register_channel(topic, "msgpack", sid)
            w.add_message(ch[topic], int(round(t * 1e9)), payload, time.time_ns())

        put("meta/start", encode({"v": 1, "scene_name": scene.name}), 0.0)
        put("scene/description", describe_scene(scene).encode(), 0.0)
        for i, s in enumerate(states):
            put("state", s.encode(), s.sim_time)
            put("sync", synth_sync(scene, i).encode(), s.sim_time)
            if i % 4 == 0:
                fr = frames[i // 4]
                put("camera/front/rgb", fr.encode(), s.sim_time)
        put("meta/end", encode({"v": 1, "success": True, "note": "old"}), states[-1].sim_time)
        w.finish()


def test_format1_and_format2_files_load_the_same(tmp_path, scene):
    """Old msgpack files still load, into the same arrays and frames a new file gives."""
    states = [synth_state(scene, i) for i in range(40)]
    frames = [synth_frame("front", 48, 27, k) for k in range(10)]
    old = tmp_path / "old.mcap"
    _write_format1(old, scene, states, frames)
    new = tmp_path / "new.mcap"
    with Recorder(new, scene) as rec:
        for i, s in enumerate(states):
            assert rec.write_state(s) and rec.write_sync(synth_sync(scene, i))
            if i % 4 == 0:
                assert rec.write_frame("front", frames[i // 4])
    a, b = load_recording(old), load_recording(new)
    assert a.complete and b.complete and len(a) == len(b) == 40
    for name in ("t", "seq", "q", "qd", "q_des", "body_pos", "body_quat", "ee_pos", "traj_id",
                 "traj_progress", "traj_done", "mode"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    # format 1 held log times in whole ns; format 2 keeps the sim time as it was
    assert np.allclose(a.sync.t, b.sync.t, rtol=0, atol=1e-9)
    assert np.array_equal(a.sync.seq, b.sync.seq)
    assert np.allclose(a.frames["front"].t, b.frames["front"].t, rtol=0, atol=1e-9)
    for k in range(10):
        assert a.frames["front"][k] == b.frames["front"][k] == frames[k]
    # the new file's log times are the wall clock; the old one's were sim time
    assert min(m.log_time for m in iter_messages(new)) > 1.7e18
    assert max(m.log_time for m in iter_messages(old)) < 1e10


def test_a_foreign_encoding_is_refused_by_name(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "json.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("Thing", "jsonschema", b"{}")
        w.add_message(w.register_channel("state", "json", sid), 1, b"{}", 1)
        w.finish()
    with pytest.raises(RecordingError, match=r"json\.mcap.*'state'.*'json'.*protobuf.*msgpack"):
        load_recording(path)


def test_an_odd_payload_costs_one_message_not_the_recording(tmp_path, scene):
    """The writer thread turns payloads into protobuf: a state whose fields have odd types is
    kept (as its wire bytes) and the states after it are still recorded."""
    path = tmp_path / "odd.mcap"
    with Recorder(path, scene) as rec:
        assert rec.write_state(encode({"v": 1, "sim_time": 0.5, "seq": "x", "bodies": 3}), 0.5)
        good = synth_state(scene, 40)
        assert rec.write_state(good)
    st = rec.close()
    assert st["error"] is None
    r = load_recording(path)
    assert r.complete and r.invalid == 1 and r.seq.tolist() == [40]
