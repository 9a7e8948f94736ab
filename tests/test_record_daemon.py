"""Recording from a running twind: ctl/record, --record, crash safety, reader equality."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from realissim.protocol import request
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
