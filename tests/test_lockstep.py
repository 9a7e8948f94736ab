"""The lockstep contract as protocol/README.md states it, driven by a minimal world client."""

from __future__ import annotations

import time

import numpy as np
import pytest

from realissim.protocol import request
from realissim.protocol.keys import Keys
from realissim.protocol.messages import (
    CameraFrame,
    Event,
    ModeRequest,
    ResetRequest,
    State,
    Trajectory,
)
from realissim.twind.scene import load_scene, with_real_cameras

from .conftest import Collector, Daemon

W, H = 64, 36


def _scene_file(tmp_path) -> str:
    src = with_real_cameras(load_scene("pusht").source, W, H)
    path = tmp_path / "small.yaml"
    path.write_text(src)
    return str(path)


class World:
    """A lockstep world written from the README: answer each state with one frame per camera
    stamped with that state's sim_time."""

    def __init__(self, session, keys: Keys, cams: list[str]):
        self.s, self.keys, self.cams = session, keys, cams
        self.pubs = {c: session.declare_publisher(keys.camera_rgb(c)) for c in cams}
        self.seen: list[tuple[int, float]] = []
        self.img = np.full((H, W, 3), 90, np.uint8)
        self.sub = session.declare_subscriber(keys.state, self._on_state)
        self.traj_pub = session.declare_publisher(keys.cmd_trajectory)
        self.n = 0
        self.command_at = 10  # after this state, before its frames: a trajectory

    closing = False

    def _on_state(self, sample) -> None:
        if self.closing:
            return
        st = State.decode(sample.payload.to_bytes())
        if self.seen and st.seq <= self.seen[-1][0]:
            return  # a republished state while the twin waits: answered already
        self.seen.append((st.seq, st.sim_time))
        if st.seq == self.command_at:
            q = np.tile(st.q, (32, 1))
            q[:, 0] += 0.2 * np.linspace(0, 1, 32)
            self.traj_pub.put(Trajectory(np.column_stack([q, np.linspace(0, 1, 32)]),
                                         0.2).encode())
        for c in self.cams:
            self.n += 1
            self.pubs[c].put(CameraFrame.from_image(self.img, self.n, time.time(),
                                                    sim_time=st.sim_time).encode())

    def close(self) -> None:
        self.closing = True
        time.sleep(0.05)  # a callback in flight finishes before its publishers go
        self.sub.undeclare()
        self.traj_pub.undeclare()
        for p in self.pubs.values():
            p.undeclare()


@pytest.mark.parametrize("mode", ["online", "offline"])
def test_lockstep_world_drives_the_twin_repeatably(tmp_path, mode):
    """The twin waits for the world's frames in either mode: every tick advances exactly one
    period, the first tick comes at once (the state before tick 1 is published), and two runs
    give the same states."""
    scene = _scene_file(tmp_path)
    runs = []
    for _ in range(2):
        # a lag under one period (1/240 s): every tick waits for the frames of the one before
        d = Daemon("--scene", scene, "--lockstep", "0.001", "--mode", mode, "--rate", "240",
                   "--no-correction")
        s = d.client()
        try:
            cams = [c.name for c in load_scene(scene).cameras if c.real]
            world = World(s, d.keys, cams)
            states = Collector(s, d.keys.state, State.decode)
            t0 = time.monotonic()
            st = states.wait_for(lambda m: m.seq >= 60, timeout=60)
            first_tick_s = time.monotonic() - t0
            world.close()
            assert first_tick_s < 30, "lockstep handshake stalled"
            # without the world's frames the twin holds (free running: 240 ticks a second)
            time.sleep(0.3)  # frames already in flight are used
            held = max(m.seq for m in states.snapshot())
            time.sleep(1.0)
            assert max(m.seq for m in states.snapshot()) <= held + 1
            seqs = sorted({m.seq: m for m in states.snapshot()}.items())
            times = np.array([m.sim_time for _, m in seqs if m.seq <= 60])
            assert np.allclose(np.diff(times), 1 / 240, atol=1e-9), "a tick ran without frames"
            assert st.mode == mode
            runs.append({k: (m.sim_time, m.q.copy(), m.traj_id, m.traj_index)
                         for k, m in seqs if k <= 60})
            ans = request(s, d.keys.info)
            assert ans["lockstep"] == pytest.approx(0.001)
            states.close()
        finally:
            s.close()
            d.stop()
    common = sorted(set(runs[0]) & set(runs[1]))
    assert len(common) > 50
    # the world's trajectory moved the arm, at the same tick in both runs
    assert np.ptp([runs[0][k][1][0] for k in common]) > 0.01
    for k in common:
        a, b = runs[0][k], runs[1][k]
        assert a[0] == b[0] and np.array_equal(a[1], b[1]), (k, a, b)


def _idle_twin(tmp_path) -> Daemon:
    """A lockstep twin that no world paces: it waits up to 5 s before each tick."""
    return Daemon("--scene", _scene_file(tmp_path), "--lockstep", "--mode", "offline",
                  "--no-correction")


def test_lockstep_twin_holds_without_frames_and_reset_answers(tmp_path):
    d = _idle_twin(tmp_path)
    s = d.client()
    try:
        states = Collector(s, d.keys.state, State.decode)
        # no world: the twin republishes its state before tick 1 while it waits (up to 5 s)
        first = states.wait_for(lambda m: True, timeout=30)
        assert first.seq == 0 and first.sim_time == 0.0
        ans = request(s, d.keys.ctl_mode, ModeRequest("offline"))
        assert ans["ok"]
        ans = request(s, d.keys.ctl_reset, ResetRequest(to_initial=True))
        assert ans["ok"] and ans["seq"] == 0  # the last state published before the reset
        states.close()
    finally:
        s.close()
        assert d.stop() == 0


def test_a_waiting_lockstep_twin_reports_a_suppressed_flood_before_its_next_tick(tmp_path):
    """The rate limit's report comes while the twin waits for frames, not seconds later."""
    d = _idle_twin(tmp_path)
    s = d.client()
    try:
        states = Collector(s, d.keys.state, State.decode)
        events = Collector(s, d.keys.events, Event.decode)
        # no world: tick 1 comes after the 5 s wait; the flood starts right after it, so the
        # next tick is 5 s away
        states.wait_for(lambda m: m.seq == 1, timeout=30)
        pub = s.declare_publisher(d.keys.cmd_trajectory)
        for _ in range(100):
            pub.put(b"not msgpack")
        report = events.wait_for(lambda e: e.kind == "suppressed", timeout=4.0)
        assert report.detail["suppressed"]["rejected"] > 0
        assert states.latest().seq == 1  # still waiting for tick 2
        pub.undeclare()
        events.close()
        states.close()
    finally:
        s.close()
        assert d.stop() == 0


def test_lab_joining_a_waiting_twin_sends_its_first_frame_at_the_twin_time(tmp_path):
    """The start handshake: a lab that joins while the twin holds at a sim time off the lab's
    frame grid (here 1/60 s vs 25 fps) captures at that time at once, so the twin's next tick
    needs no lockstep timeout. The lab used to wait for the next grid point, a frame period
    ahead, while the twin waited 5 s for a frame it would never get."""
    import os
    import subprocess
    import sys

    from realissim.protocol.messages import Event

    d = Daemon("--scene", _scene_file(tmp_path), "--lockstep", "--no-correction")
    s = d.client()
    lab = None
    try:
        states = Collector(s, d.keys.state, State.decode)
        events = Collector(s, d.keys.events, Event.decode)
        # no world yet: the twin times out once and holds at 1/60 s, off a 25 fps grid
        states.wait_for(lambda m: m.seq >= 1, timeout=60)
        cam = next(c.name for c in load_scene(_scene_file(tmp_path)).cameras if c.real)
        frames = Collector(s, d.keys.camera_rgb(cam), CameraFrame.decode)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        lab = subprocess.Popen(
            [sys.executable, "-m", "realissim.clients.lab.main", "--connect", d.endpoint,
             "--twin", d.twin, "--lockstep", "--width", str(W), "--height", str(H),
             "--no-shadows", "--fps", "25"],
            stdout=open(tmp_path / "lab.log", "w"), stderr=subprocess.STDOUT, env=env)
        first = frames.wait_for(lambda m: True, timeout=90)
        held = [m.sim_time for m in states.snapshot() if m.seq >= 1]
        assert first.sim_time in held, (first.sim_time, sorted(set(held)))
        anchor = first.sim_time
        states.wait_for(lambda m: m.sim_time >= anchor + 10 / 60 - 1e-9, timeout=60)
        late = [e.reason for e in events.snapshot() if e.kind == "warning"
                and "lockstep" in e.reason and f"{anchor:.3f}" in e.reason]
        assert not late, late
        for c in (states, events, frames):
            c.close()
    finally:
        if lab is not None:
            lab.terminate()
            lab.wait(20)
        s.close()
        d.stop()
