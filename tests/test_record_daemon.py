"""Recording from a running twind: ctl/record, --record, crash safety, reader equality."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from realissim.protocol import request
from realissim.protocol.keys import Keys
from realissim.protocol.messages import RecordRequest, State, Trajectory
from realissim.protocol.recording import load_recording
from realissim.twind.scene import load_scene

from .conftest import Collector, Daemon

SCENE = load_scene("pusht")


def _swing(q0: np.ndarray, m: int = 32) -> np.ndarray:
    q = np.tile(q0, (m, 1))
    q[:, 0] += 0.3 * np.sin(np.linspace(0, np.pi, m))
    return np.column_stack([q, np.linspace(0, 1, m)])


def test_kill9_leaves_readable_recording(tmp_path):
    d = Daemon("--record", str(tmp_path))
    s = d.client()
    try:
        d.wait_ready(s)
        s.put(d.keys.cmd_trajectory, Trajectory(_swing(SCENE.robot.q_init), 4.0).encode())
        time.sleep(5.5)
    finally:
        s.close()
        d.stop(signal.SIGKILL)
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    rec = load_recording(files[0])
    assert not rec.complete  # killed: no footer, yet readable
    run = rec.longest_run()
    assert run.duration >= 4.0, f"only {run.duration:.2f} s of contiguous 60 Hz states"
    assert np.allclose(np.diff(rec.t[run.start:run.stop]), 1 / 60, atol=1e-6)
    assert len(rec.commands) == 1
    assert np.ptp(rec.q[:, 0]) > 0.1  # the trajectory is in the recording


@pytest.fixture()
def record_daemon(tmp_path):
    """A twind whose ctl/record folder is ``tmp_path``."""
    d = Daemon("--record-dir", str(tmp_path))
    s = d.client()
    try:
        d.wait_ready(s)
        yield d, s
    finally:
        s.close()
        assert d.stop() == 0, d.output()[-3000:]


def test_ctl_record_round_trips_published_states(tmp_path, record_daemon):
    d, s = record_daemon
    states = Collector(s, d.keys.state, State.decode)
    path = tmp_path / "demo.mcap"
    ans = request(s, d.keys.ctl_record, RecordRequest("start", "demo.mcap", note="unit test"))
    assert ans["ok"], ans
    s.put(d.keys.cmd_trajectory, Trajectory(_swing(SCENE.robot.q_init), 1.0).encode())
    time.sleep(1.5)
    ans = request(s, d.keys.ctl_record, RecordRequest("stop", success=True, note="done"))
    assert ans["ok"] and ans["states"] > 60, ans
    time.sleep(0.2)
    states.close()
    rec = load_recording(path)
    assert rec.complete and rec.success is True and rec.scene_hash == SCENE.hash
    pub = {m.seq: m for m in states.snapshot()}
    common = [i for i, q in enumerate(rec.seq) if int(q) in pub]
    assert len(common) > 0.9 * len(rec.seq)
    for i in common:
        m = pub[int(rec.seq[i])]
        assert np.array_equal(rec.q[i], m.q) and np.array_equal(rec.q_des[i], m.q_des)
        assert np.array_equal(rec.body_pos[i], m.bodies.pos)
        assert rec.t[i] == m.sim_time
    assert request(s, d.keys.ctl_record, RecordRequest("stop"))["ok"] is False


def test_ctl_record_stays_inside_its_folder(tmp_path, record_daemon):
    d, s = record_daemon
    outside = tmp_path.parent / f"outside-{d.twin}"
    (tmp_path / "dangling.mcap").symlink_to(outside / "x.mcap")
    (tmp_path / "taken.mcap").write_bytes(b"keep")
    ans = request(s, d.keys.ctl_record, RecordRequest("start", "good.mcap"))
    assert ans["ok"], ans
    bad = ["../escape.mcap", str(outside / "abs.mcap"), "a/b.mcap", "..", ".hidden.mcap",
           "dangling.mcap", "taken.mcap", "nul\x00.mcap"]
    for path in bad:
        ans = request(s, d.keys.ctl_record, RecordRequest("start", path))
        assert ans["ok"] is False and "cannot start" in ans["reason"], (path, ans)
    # the refused requests left the running recording alone
    st = request(s, d.keys.ctl_record, RecordRequest("status"))
    assert st["ok"] and st["recording"] and st["path"].endswith("good.mcap"), st
    assert request(s, d.keys.ctl_record, RecordRequest("stop"))["ok"]
    assert not outside.exists()
    assert (tmp_path / "taken.mcap").read_bytes() == b"keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling.mcap", "good.mcap",
                                                          "taken.mcap"]
    # a sub-folder name gets a fresh file inside it
    ans = request(s, d.keys.ctl_record, RecordRequest("start", "session1"))
    assert ans["ok"] and ans["path"].startswith(str(tmp_path / "session1")), ans
    assert request(s, d.keys.ctl_record, RecordRequest("stop"))["ok"]


# decodes a recording with the mcap library's protobuf decoder alone: no realissim import
_MCAP_DECODE = r"""
import json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

out = {"schemas": {}, "counts": {}, "state_sim_time": [], "state_seq": [], "log_time": [],
       "frames": [], "calibration": None, "tf_children": set(), "events": []}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, m in reader.iter_decoded_messages():
        t = channel.topic
        out["schemas"][t] = [schema.encoding, schema.name, channel.message_encoding]
        out["counts"][t] = out["counts"].get(t, 0) + 1
        if t == "state":
            out["state_sim_time"].append(m.sim_time)
            out["state_seq"].append(m.seq)
            out["log_time"].append(message.log_time)
        elif t == "camera/front/rgb":
            out["frames"].append([m.frame_id, m.width, m.height, m.encoding, len(m.data),
                                  m.data[:3].hex()])
        elif t == "camera/front/info":
            out["calibration"] = [m.frame_id, m.width, m.height, list(m.K)]
        elif t == "tf":
            out["tf_children"].update(tr.child_frame_id for tr in m.transforms)
        elif t == "events":
            out["events"].append([m.kind, m.reason])
out["tf_children"] = sorted(out["tf_children"])
out["realissim_imported"] = any(k.startswith("realissim") for k in sys.modules)
print(json.dumps(out))
"""

# loads a recording with Rerun's own MCAP loader (rerun.chunk.McapReader): entities, values
_RERUN_LOAD = r"""
import json, sys
import pyarrow as pa
from rerun.chunk import McapReader

out = {"entities": {}, "state_sim_time": [], "image_formats": [], "pinhole": None}
for chunk in McapReader(sys.argv[1]).stream():
    rb = chunk.to_record_batch()
    names = [n for n in rb.schema.names if ":" in n and not n.startswith("Mcap")]
    out["entities"].setdefault(chunk.entity_path, set()).update(names)
    if chunk.entity_path == "/state" and "realissim.State:message" in names:
        for row in rb.column("realissim.State:message").to_pylist():
            for m in row:
                out["state_sim_time"].append(m["sim_time"])
    if chunk.entity_path == "/camera/front/rgb" and "Image:format" in names:
        out["image_formats"] += [r[0] for r in rb.column("Image:format").to_pylist()]
    if chunk.entity_path == "/camera/front/info" and "Pinhole:resolution" in names:
        out["pinhole"] = rb.column("Pinhole:resolution").to_pylist()[0][0]
out["entities"] = {k: sorted(v) for k, v in out["entities"].items()}
out["realissim_imported"] = any(k.startswith("realissim") for k in sys.modules)
print(json.dumps(out, default=str))
"""


def _run_outside(script: str, path, tmp_path) -> dict:
    """Run ``script`` on ``path`` in a fresh interpreter that cannot import this checkout."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(  # keep other entries (site dirs), drop realissim's
        p for p in env.get("PYTHONPATH", "").split(os.pathsep)
        if p and not (Path(p) / "realissim").exists())
    out = subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True,
                         text=True, env=env, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_record_frames_from_the_cli_other_tools_decode(tmp_path):
    """``twind serve --record DIR --record-frames``: the file is named by scene and time,
    holds the frames, infos, events and robot/measured the twin received, replays through
    the reader and decodes with mcap's protobuf decoder and Rerun's MCAP loader alone."""
    import re

    import mcap_protobuf  # noqa: F401  (the [dev] extra installs mcap's decoder; CI fails without it)

    from realissim.protocol.messages import CameraFrame, CameraInfo, Event, RobotMeasured
    from realissim.protocol.recording import iter_messages
    from realissim.twind.scene import with_real_cameras
    w, h = 32, 24
    scene_path = tmp_path / "small.yaml"
    scene_path.write_text(with_real_cameras(SCENE.source, w, h))
    out_dir = tmp_path / "rec"
    d = Daemon("--record", str(out_dir), "--record-frames", scene=str(scene_path))
    s = d.client()
    sent: list[bytes] = []
    try:
        d.wait_ready(s)
        states = Collector(s, d.keys.state, State.decode)
        K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
        s.put(d.keys.camera_info("front"), CameraInfo(w, h, K, np.eye(4)).encode())
        s.put(d.keys.robot_measured, RobotMeasured(5, time.time(), SCENE.robot.q_init,
                                                   np.zeros(7), "following", 0.001).encode())
        s.put(d.keys.events, Event("info", "operator note from the test", "pytest").encode())
        rng = np.random.default_rng(7)
        for k in range(12):
            img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            st = states.latest()
            payload = CameraFrame.from_image(img, 100 + k, time.time(),
                                             sim_time=st.sim_time if st else -1.0).encode()
            s.put(d.keys.camera_rgb("front"), payload)
            sent.append(payload)
            time.sleep(0.05)
        last = states.wait_for(lambda m: True, timeout=60) and states.latest().seq
        states.wait_for(lambda m: m.seq >= last + 20, timeout=60)  # all of it handled
        states.close()
    finally:
        s.close()
        assert d.stop() == 0, d.output()[-3000:]
    files = sorted(out_dir.glob("*.mcap"))
    assert len(files) == 1
    assert re.fullmatch(r"pusht-\d{8}-\d{6}\.mcap", files[0].name), files[0].name

    rec = load_recording(files[0])
    assert rec.complete and len(rec) >= 20
    front = rec.frames["front"]  # what the README shows
    assert [front[i].encode() for i in range(len(front))] == sent  # byte for byte, in order
    assert np.array_equal(front.image(3), CameraFrame.decode(sent[3]).image())
    by_topic: dict[str, list] = {}
    for m in iter_messages(files[0]):
        by_topic.setdefault(m.topic, []).append(m)
    assert RobotMeasured.decode(by_topic["robot/measured"][0].data).seq == 5
    reasons = [Event.decode(m.data).reason for m in by_topic["events"]]
    assert "operator note from the test" in reasons
    assert any("twind started" in r for r in reasons)  # the twin's own events too
    info = CameraInfo.decode(by_topic["camera/front/info"][0].data)
    assert np.array_equal(info.K, K)

    mc = _run_outside(_MCAP_DECODE, files[0], tmp_path)
    assert not mc["realissim_imported"]
    for topic in ("state", "sync", "camera/front/rgb", "camera/front/info", "tf", "events",
                  "robot/measured", "scene/description", "meta/start", "meta/end"):
        assert mc["schemas"][topic][0] == "protobuf" == mc["schemas"][topic][2], topic
    assert mc["schemas"]["camera/front/rgb"][1] == "foxglove.RawImage"
    assert mc["schemas"]["camera/front/info"][1] == "foxglove.CameraCalibration"
    assert mc["schemas"]["tf"][1] == "foxglove.FrameTransforms"
    assert mc["state_seq"] == rec.seq.tolist() and mc["state_sim_time"] == rec.t.tolist()
    # log times are the wall clock (this year), not sim time from 1970
    assert min(mc["log_time"]) > 1.7e18 and rec.t[-1] < 100
    assert [f[:5] for f in mc["frames"]] == [["front", w, h, "rgb8", w * h * 3]] * len(sent)
    assert [f[5] for f in mc["frames"]] == [CameraFrame.decode(p).data[:3].hex() for p in sent]
    assert mc["calibration"] == ["front", w, h, K.ravel().tolist()]
    assert {"tblock", "ee", "front"} <= set(mc["tf_children"])
    assert ["info", "operator note from the test"] in mc["events"]

    rr = _run_outside(_RERUN_LOAD, files[0], tmp_path)
    assert not rr["realissim_imported"]
    ents = rr["entities"]
    assert "Image:buffer" in ents["/camera/front/rgb"]  # foxglove.RawImage became an Image
    assert "Pinhole:image_from_camera" in ents["/camera/front/info"]
    assert "Transform3D:translation" in ents["/tf"]
    assert "realissim.State:message" in ents["/state"]  # protobuf reflection
    assert rr["state_sim_time"] == rec.t.tolist()
    assert len(rr["image_formats"]) == len(sent)
    assert rr["pinhole"] == [w, h]


def test_a_record_frames_file_replays_through_realissim_camera(tmp_path):
    """The Checks line of issue 13: ``twind --record-frames`` then ``realissim-camera replay``
    republishes the recorded frames byte for byte (it used to find no frames at all)."""
    import os
    import subprocess
    import sys

    from realissim.protocol.messages import CameraFrame
    from realissim.protocol.session import open_session
    from realissim.twind.scene import with_real_cameras

    from .conftest import free_port

    w, h = 32, 24
    scene_path = tmp_path / "small.yaml"
    scene_path.write_text(with_real_cameras(SCENE.source, w, h))
    d = Daemon("--record", str(tmp_path / "rec"), "--record-frames", scene=str(scene_path))
    s = d.client()
    sent = []
    try:
        d.wait_ready(s)
        for k in range(8):
            img = np.full((h, w, 3), 10 * k, np.uint8)
            sent.append(CameraFrame.from_image(img, k, time.time()).encode())
            s.put(d.keys.camera_rgb("left"), sent[-1])
            time.sleep(0.05)
        states = Collector(s, d.keys.state, State.decode)
        last = states.wait_for(lambda m: True, timeout=60).seq
        states.wait_for(lambda m: m.seq >= last + 10, timeout=60)
        states.close()
    finally:
        s.close()
        assert d.stop() == 0
    (path,) = (tmp_path / "rec").glob("*.mcap")

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session("router", listen=[endpoint])
    client = open_session("client", connect=[endpoint])
    got: list[bytes] = []
    sub = client.declare_subscriber(Keys("replayed").camera_rgb("left"),
                                    lambda smp: got.append(smp.payload.to_bytes()))
    try:
        out = subprocess.run(
            [sys.executable, "-m", "realissim.clients.camera.main", "replay", "--recording",
             str(path), "--twin", "replayed", "--connect", endpoint, "--wait-subscriber", "20",
             "--speed", "0"], capture_output=True, text=True, timeout=120,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        assert out.returncode == 0, out.stdout + out.stderr
        end = time.monotonic() + 5
        while len(got) < len(sent) and time.monotonic() < end:
            time.sleep(0.05)
        assert got == sent
    finally:
        sub.undeclare()
        client.close()
        router.close()
