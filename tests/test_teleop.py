"""realissim-teleop: Pink planar IK against the twin's FK, key decoding, a real pty, and
scripted key presses moving the pusher in the plane of an offline Twin and of a real twind."""

from __future__ import annotations

import os
import pty
import select
import subprocess
import sys
import termios
import time

import numpy as np
import pytest

from realissim.clients.teleop.client import TwinLink, run_teleop
from realissim.clients.teleop.inputs import (
    KEYMAPS,
    Command,
    GamepadInput,
    InputError,
    Key,
    KeyboardInput,
    KeyDecoder,
    KeyState,
    SpaceMouseInput,
    open_device,
)
from realissim.clients.teleop.main import main as teleop_main
from realissim.clients.teleop.teleop import TeleopController
from realissim.policy.driver import TipDriver, Workspace
from realissim.policy.ik import IKError, PlanarIK
from realissim.protocol import request
from realissim.protocol.codec import decode
from realissim.protocol.limits import DQ_MAX, JOINT_NAMES, Q_MAX, Q_MIN
from realissim.protocol.messages import BodyPose, ResetRequest, State
from realissim.protocol.recording import iter_messages
from realissim.twind.describe import describe_scene
from realissim.twind.physics.model import build_model
from realissim.twind.scene import load_scene
from realissim.twind.twin import Twin

from .conftest import Collector

SCENE = load_scene("pusht")
DESC = describe_scene(SCENE)
TICK = 1 / 60
HEIGHT = 0.0125


@pytest.fixture(scope="module")
def ik() -> PlanarIK:
    return PlanarIK.from_scene(DESC, height=HEIGHT)


class TwinTip:
    """The pusher tip on the twin's own MuJoCo model: the reference the IK must agree with."""

    def __init__(self, scene):
        import mujoco

        self._mj = mujoco
        self.m, self.idx = build_model(scene)
        self.d = mujoco.MjData(self.m)
        self.local = np.array([0.0, 0.0, scene.robot.tool.tip_offset])

    def tip(self, q: np.ndarray) -> np.ndarray:
        self.d.qpos[self.idx.arm_qpos] = q
        self._mj.mj_kinematics(self.m, self.d)
        b = self.idx.tool_body
        return self.d.xpos[b] + self.d.xmat[b].reshape(3, 3) @ self.local


@pytest.fixture(scope="module")
def kin() -> TwinTip:
    return TwinTip(SCENE)


# ---------------------------------------------------------------- IK
def test_ik_model_matches_the_twin(ik, kin):
    """Same joints in the same order, and the same pusher tip for any q."""
    m, idx = kin.m, kin.idx
    import mujoco

    mj_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.dof_jntid[a])
                for a in idx.arm_qvel]
    pin_names = [ik.model.names[i] for i in range(1, ik.model.njoints)]
    assert pin_names == mj_names == list(JOINT_NAMES)
    rng = np.random.default_rng(1)
    err = max(np.abs(ik.tip(q) - kin.tip(q)).max()
              for q in rng.uniform(Q_MIN, Q_MAX, size=(200, 7)))
    assert err < 1e-6, f"Pinocchio and MuJoCo disagree on the tip by {err * 1e3:.4f} mm"
    # and the scene's q_init puts the tip where pusht.yaml says (0.42, -0.18, 0.06)
    assert np.allclose(ik.tip(SCENE.robot.q_init), [0.42, -0.18, 0.06], atol=1e-3)


def test_ik_tracks_a_circle_in_the_plane(ik, kin):
    q, _ = ik.solve(np.array([0.55, 0.0, HEIGHT]), SCENE.robot.q_init)
    assert np.linalg.norm(kin.tip(q) - [0.55, 0.0, HEIGHT]) < 1e-3
    zs, errs, tilts = [], [], []
    t0 = time.perf_counter()
    n = 240
    for k in range(n):  # 4 s, 0.12 m radius at ~0.19 m/s
        a = 2 * np.pi * (k + 1) / n
        target = np.array([0.55 + 0.12 * np.sin(a), 0.12 * (1 - np.cos(a))])
        q_next = ik.step(q, target, TICK)
        assert np.all(np.abs(q_next - q) <= DQ_MAX * TICK + 1e-9), "joint speed limit broken"
        q = q_next
        tip = kin.tip(q)  # checked with the twin's own FK
        zs.append(tip[2])
        errs.append(np.linalg.norm(tip[:2] - target))
        tilts.append(ik.tilt(q))
        assert np.all(q >= ik.q_lo - 1e-9) and np.all(q <= ik.q_hi + 1e-9)
    per_step = (time.perf_counter() - t0) / n
    assert max(abs(z - HEIGHT) for z in zs) < 5e-4, "tip left the plane"
    assert max(errs) < 3e-3, f"tip lags the target by up to {max(errs) * 1e3:.1f} mm"
    assert np.degrees(max(tilts)) < 1.0, "tool no longer points down"
    print(f"\nPink planar IK step: {per_step * 1e3:.2f} ms")


def test_ik_respects_limits_on_unreachable_targets(ik):
    q = SCENE.robot.q_init.copy()
    for _ in range(300):  # 1.5 m away: far out of reach
        q = ik.step(q, np.array([1.5, 0.3]), TICK)
        assert np.all(q >= Q_MIN + 0.049) and np.all(q <= Q_MAX - 0.049)
    assert np.all(np.isfinite(q))


@pytest.mark.parametrize("args, match", [
    ((np.zeros(6), np.zeros(2), TICK), "shape"),
    ((np.full(7, np.nan), np.zeros(2), TICK), "NaN"),
    ((SCENE.robot.q_init, np.array([np.inf, 0.0]), TICK), "target_xy"),
    ((SCENE.robot.q_init, np.zeros(3), TICK), "target_xy"),
    ((SCENE.robot.q_init, np.zeros(2), 0.0), "dt"),
])
def test_ik_bad_input_is_named(ik, args, match):
    with pytest.raises(IKError, match=match):
        ik.step(*args)


# ---------------------------------------------------------------- keys
def test_key_decoding_of_raw_terminal_bytes():
    d = KeyDecoder()
    assert d.feed(b"\x1b[A\x1b[B\x1b[C\x1b[D") == [Key("up"), Key("down"), Key("right"),
                                                 Key("left")]
    # shift+arrow (xterm modifier 2), shift+ctrl (6), plain with params (1), SS3 arrows
    assert d.feed(b"\x1b[1;2A\x1b[1;6D\x1b[1;5C\x1bOB") == [
        Key("up", True), Key("left", True), Key("right", False), Key("down")]
    assert d.feed(b"wAsD") == [Key("w"), Key("a", True), Key("s"), Key("d", True)]
    assert d.feed(b"\r\x7f\x03q") == [Key("enter"), Key("backspace"), Key("ctrl-c"), Key("q")]
    # a sequence split over reads waits for its end
    assert d.feed(b"\x1b") == [] and d.feed(b"[1;") == [] and d.feed(b"2B") == [Key("down", True)]
    # F5 and non-ASCII bytes are swallowed; a lone ESC comes out on flush
    assert d.feed(b"\x1b[15~\xc3\xa9") == []
    assert d.feed(b"\x1b") == [] and d.flush() == [Key("escape")]
    assert d.feed(b"\x1bx") == [Key("escape"), Key("x")]


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_key_state_holds_repeats_and_actions():
    clk = FakeClock()
    ks = KeyState(KEYMAPS["arrows"], first_hold=0.5, repeat_hold=0.1, clock=clk)
    ks.press(Key("up"))
    c = ks.command()
    assert (c.vx, c.vy, c.fast) == (1.0, 0.0, False)
    clk.t = 0.45
    ks.press(Key("up"))  # auto-repeat: keeps moving
    clk.t = 0.54
    assert ks.command().vx == 1.0
    clk.t = 0.56
    assert ks.command().vx == 0.0  # released: no repeat came for 0.1 s
    ks.press(Key("left", shift=True))
    ks.press(Key("down"))
    c = ks.command()
    assert (c.vx, c.vy, c.fast) == (-1.0, 1.0, True)
    ks.press(Key("r"))
    ks.press(Key("s"))
    assert ks.command().actions == ["record", "stop"]
    assert ks.command().actions == []  # actions come once
    wasd = KeyState(KEYMAPS["wasd"], clock=clk)
    for k in ("s", "enter", "backspace", "q"):
        wasd.press(Key(k))
    c = wasd.command()
    assert c.vx == -1.0 and c.actions == ["stop", "discard", "quit"]


def test_keyboard_in_a_real_pty_and_terminal_restored():
    master, slave = os.openpty()
    try:
        before = termios.tcgetattr(slave)
        kb = KeyboardInput("arrows", fd=slave)
        raw = termios.tcgetattr(slave)
        assert not raw[3] & termios.ICANON and not raw[3] & termios.ECHO
        os.write(master, b"\x1b[1;2Ar")
        time.sleep(0.05)
        c = kb.poll()
        assert c.vx == 1.0 and c.fast and c.actions == ["record"]
        kb.close()
        assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


def test_keyboard_without_a_terminal_is_a_clear_error():
    r, w = os.pipe()
    try:
        with pytest.raises(InputError, match="terminal"):
            KeyboardInput(fd=r)
    finally:
        os.close(r)
        os.close(w)


def test_missing_device_libraries_are_clear_errors(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyspacemouse", None)  # import fails as if absent
    monkeypatch.setitem(sys.modules, "inputs", None)
    with pytest.raises(InputError, match="pip install pyspacemouse"):
        SpaceMouseInput()
    with pytest.raises(InputError, match="pip install inputs"):
        GamepadInput()
    with pytest.raises(InputError, match="unknown input device"):
        open_device("joystick")


# ---------------------------------------------------------------- teleop in the twin
class ScriptedKeys:
    """Raw terminal bytes typed at given times, through the real decoder and key state."""

    def __init__(self, script: list[tuple[float, bytes]], clock: FakeClock):
        self.script = sorted(script)
        self.clock = clock
        self.dec = KeyDecoder()
        self.state = KeyState(KEYMAPS["arrows"], clock=clock)

    def poll(self) -> Command:
        while self.script and self.script[0][0] <= self.clock.t:
            for k in self.dec.feed(self.script.pop(0)[1]):
                self.state.press(k)
        return self.state.command()


def _held(t0: float, t1: float, seq: bytes, every: float = 1 / 30) -> list[tuple[float, bytes]]:
    """A key held from t0 to t1: the first press and terminal auto-repeats."""
    return [(t0, seq)] + [(t, seq) for t in np.arange(t0 + 0.5, t1, every)]


def test_key_presses_move_the_pusher_in_the_plane_offline(ik):
    twin = Twin(SCENE, mode="offline")
    # the block out of the pusher's way: this test is about the plane, not pushing
    twin.apply_reset(ResetRequest(bodies={"tblock": BodyPose(np.array([0.65, 0.3, 0.0]),
                                                             np.array([1.0, 0, 0, 0]))}))
    out = twin.tick({})
    clk = FakeClock()
    script = (_held(1.5, 3.0, b"\x1b[A")  # up: +x at 5 cm/s
              + _held(3.5, 4.5, b"\x1b[1;2D")  # shift+left: +y at 15 cm/s
              + _held(5.0, 6.0, b"k"))  # k: -x
    keys = ScriptedKeys(script, clk)
    ctl = TeleopController(Workspace(), speed=0.05, fast_speed=0.15, height=HEIGHT)
    drv = TipDriver(ik)
    ctl.reset(ik.tip(out.state.q_des))
    trace = []
    for tick in range(int(7.0 * 60)):
        st = out.state
        clk.t = st.sim_time
        if tick % 2 == 0:  # 30 Hz commands of 4 waypoints, as the client sends them
            ctl.update(keys.poll(), 2 * TICK, tip_xy=ik.tip(st.q_des)[:2])
            twin.apply_trajectory(drv.trajectory(st.q_des, ctl.tips(4, TICK), st.seq))
        out = twin.tick({})
        s = out.state
        trace.append((s.sim_time, *s.ee_pos, *s.q))
    tr = np.array(trace)
    t, ee, q = tr[:, 0], tr[:, 1:4], tr[:, 4:]
    assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX), "joint limits exceeded"

    def at(tt: float) -> np.ndarray:
        return ee[np.searchsorted(t, tt)]

    # the pusher came down to the plane and stayed there within 2 mm
    plane = t > 1.4
    assert np.abs(ee[plane, 2] - HEIGHT).max() < 0.002
    d_up = at(3.4) - at(1.45)
    d_left = at(4.9) - at(3.45)
    d_back = at(6.9) - at(4.95)
    print(f"\nkeys moved the tip by {d_up.round(4)}, {d_left.round(4)}, {d_back.round(4)}; "
          f"height within {1e3 * np.abs(ee[plane, 2] - HEIGHT).max():.2f} mm of the plane")
    # up held 1.5 s (+0.1 s of key release delay) at 5 cm/s
    assert 0.06 < d_up[0] < 0.09 and abs(d_up[1]) < 0.005
    assert 0.13 < d_left[1] < 0.19 and abs(d_left[0]) < 0.005  # shift: fast
    assert -0.065 < d_back[0] < -0.04 and abs(d_back[1]) < 0.005
    assert np.linalg.norm(at(1.45)[:2] - at(1.2)[:2]) < 0.002  # no key, no motion


def test_teleop_client_moves_the_twin_over_zenoh(daemon, ik):
    d, s = daemon
    assert request(s, d.keys.ctl_reset, ResetRequest(to_initial=True))["ok"]
    link = TwinLink(d.client(), d.keys)
    states = Collector(s, d.keys.state, State.decode)
    try:
        class Script:
            def __init__(self):
                self.t0 = time.monotonic()

            def poll(self) -> Command:
                dt = time.monotonic() - self.t0
                if dt > 4.0:
                    return Command(actions=["quit"])
                return Command(vx=0.0 if dt < 1.5 else 1.0)  # 1.5 s to reach the plane

        ctl = TeleopController(speed=0.05, height=HEIGHT)
        msgs: list[str] = []
        t0 = time.monotonic()
        stats = run_teleop(link, Script(), TipDriver(ik), ctl, rate=30, m=4, out=msgs.append)
        assert 3.9 < time.monotonic() - t0 < 6.0, "quit did not end the loop"
        assert stats.commands > 90 and stats.max_q_excess <= 0.0
        st = states.snapshot()
        ee = np.array([m.ee_pos for m in st])
        sim = np.array([m.sim_time for m in st])
        assert np.all(np.array([m.q for m in st]) >= Q_MIN)
        late = sim > sim[0] + 1.4
        assert np.abs(ee[late, 2] - HEIGHT).max() < 0.002
        moved = ee[-1, 0] - ee[np.argmax(late), 0]
        print(f"\nover Zenoh: moved {moved:.3f} m, height within "
              f"{1e3 * np.abs(ee[late, 2] - HEIGHT).max():.2f} mm")
        assert 0.08 < moved < 0.16, f"tip moved {moved:.3f} m in x"
        assert abs(ee[-1, 1] - ee[np.argmax(late), 1]) < 0.01
    finally:
        states.close()
        link.close()
        link.session.close()


def test_recording_keys_record_on_the_twin(ik, tmp_path):
    """r, s, d in the loop start and end real MCAP recordings in the daemon's record folder."""
    from .conftest import Daemon

    d = Daemon("--record-dir", str(tmp_path))
    d.wait_ready(d.client())
    link = TwinLink(d.client(), d.keys)

    class Script:
        plan = [(0.3, "record"), (1.3, "stop"), (1.6, "record"), (2.4, "discard"),
                (2.7, "quit")]

        def __init__(self):
            self.t0 = time.monotonic()

        def poll(self) -> Command:
            dt = time.monotonic() - self.t0
            acts = []
            while self.plan and self.plan[0][0] <= dt:
                acts.append(self.plan.pop(0)[1])
            return Command(actions=acts)

    msgs: list[str] = []
    try:
        run_teleop(link, Script(), TipDriver(ik), TeleopController(height=HEIGHT), out=msgs.append,
                   record_dir="")
        end = time.monotonic() + 5
        while len(msgs) < 3 and time.monotonic() < end:
            time.sleep(0.05)  # answers come back on the query thread
    finally:
        link.close()
        link.session.close()
        d.stop()
    assert len(msgs) >= 3 and all(": ok" in m for m in msgs[:3]), msgs
    files = sorted(tmp_path.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    assert len(files) == 2, files
    ends = []
    for f in files:  # the wire payloads through the protocol's reader (protobuf in the file)
        for msg in iter_messages(f, topics=["meta/end"]):
            ends.append(decode(msg.data))
    assert [(e["success"], e["note"]) for e in ends] == [(True, ""), (False, "discarded")]
    assert all(e["states"] > 20 for e in ends)  # ~1 s and ~0.8 s of 60 Hz states


def test_cli_keyboard_in_a_terminal_drives_the_twin(daemon):
    """realissim-teleop as a real process on a pty: arrow keys move the tip, q quits, and
    the terminal comes back in the mode it was in."""
    d, s = daemon
    assert request(s, d.keys.ctl_reset, ResetRequest(to_initial=True))["ok"]
    states = Collector(s, d.keys.state, State.decode)
    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    proc = subprocess.Popen([sys.executable, "-m", "realissim.clients.teleop.main",
                             "--connect", d.endpoint, "--twin", d.twin],
                            stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    out = b""

    def drain(t: float) -> None:
        nonlocal out
        end = time.monotonic() + t
        while time.monotonic() < end:
            if select.select([master], [], [], 0.02)[0]:
                out += os.read(master, 4096)

    try:
        end = time.monotonic() + 30
        while b"teleop on" not in out and time.monotonic() < end and proc.poll() is None:
            drain(0.1)
        assert b"teleop on" in out, out.decode(errors="replace")
        drain(1.5)  # the tip comes down to the plane
        x0 = states.latest().ee_pos.copy()
        for _ in range(30):
            os.write(master, b"\x1b[B")  # down arrow: toward the robot (-x)
            drain(1 / 30)
        drain(0.5)
        x1 = states.latest().ee_pos.copy()
        os.write(master, b"q")
        assert proc.wait(10) == 0, out.decode(errors="replace")
        assert termios.tcgetattr(slave) == before, "terminal mode not restored"
        assert -0.12 < x1[0] - x0[0] < -0.03 and abs(x1[1] - x0[1]) < 0.005
        assert abs(x1[2] - HEIGHT) < 0.002
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
        os.close(slave)
        states.close()


def test_cli_rejects_bad_arguments(capsys):
    assert teleop_main(["--twin", "bad/name"]) == 2
    assert "twin name" in capsys.readouterr().err
    assert teleop_main(["--scene", "no-such-scene.yaml"]) == 2
    assert "give a recording" in capsys.readouterr().err
    assert teleop_main(["--scene", "missing.mcap"]) == 2
    assert "no such recording" in capsys.readouterr().err
    assert teleop_main(["--waypoints", "0"]) == 2


def test_cli_expert_episodes_record_one_demo_each(tmp_path):
    """--expert --episodes 2 --record DIR: two MCAP files in DIR, each starting at its seeded
    random start (robot home), ending where the expert left the block, success as reported."""
    import json

    from realissim.policy.starts import random_starts
    from realissim.protocol.poses import yaw_from_quat
    from realissim.protocol.recording import load_recording

    from .conftest import Daemon

    d = Daemon("--mode", "offline", "--record-dir", str(tmp_path))
    out = tmp_path / "episodes.json"
    try:
        d.wait_ready(d.client())
        rc = teleop_main(["--connect", d.endpoint, "--twin", d.twin, "--expert", "--episodes",
                          "2", "--record", "demos", "--seed", "5", "--timeout", "40",
                          "--json", str(out)])
    finally:
        d.stop()
    rep = json.loads(out.read_text())
    assert rep["episodes"] == 2 and rep["teleported"] and not rep["lab"]
    assert rc == (0 if rep["successes"] == 2 else 1)
    files = sorted((tmp_path / "demos").glob("*.mcap"))
    assert [str(f) for f in files] == [r["recording"] for r in rep["runs"]]
    goal = DESC.body("tblock").goal
    starts = random_starts(2, 5, np.array([goal.pos[0], goal.pos[1], yaw_from_quat(goal.quat)]))
    from realissim.twind.eval_cli import load_starts

    shipped = np.array(load_starts("pusht"))
    for f, run, start in zip(files, rep["runs"], starts):
        rec = load_recording(f)
        assert rec.success is run["success"]
        # the demo starts at its start pose with the robot home, not where the last one ended
        assert np.allclose(rec.body_pos[0, 0, :2], start[:2], atol=2e-3)
        assert abs(yaw_from_quat(rec.body_quat[0, 0]) - start[2]) < 0.01
        assert np.abs(rec.q[0] - SCENE.robot.q_init).max() < 0.02
        # the whole episode, plus the ticks while the stop query travels
        assert run["seconds"] - 0.05 < rec.t[-1] - rec.t[0] < run["seconds"] + 1.0
        # not one of the 20 evaluation starts
        assert np.min(np.abs(shipped[:, :2] - start[:2]).sum(1)) > 1e-3
    assert teleop_main(["--expert", "--episodes", "0"]) == 2
    assert teleop_main(["--episodes", "2"]) == 2
    assert teleop_main(["--from-starts"]) == 2  # needs --expert
    assert teleop_main(["--expert", "--from-starts", "--start", "0.5,0,0"]) == 2


def test_lab_block_reset_over_zenoh():
    """lab/ctl/reset teleports the lab's block (episode resets) and refuses what it cannot do:
    robot q (the follower's), unknown bodies, poses off the table."""
    from realissim.clients.lab.config import load_config
    from realissim.clients.lab.node import LabNode
    from realissim.protocol.session import open_session

    from .conftest import free_port

    port = free_port()
    router = open_session("router", listen=[f"tcp/127.0.0.1:{port}"])
    client = open_session("client", connect=[f"tcp/127.0.0.1:{port}"], wait=10.0)
    node = LabNode(router, load_config(), twin="labreset")
    keys = node.keys
    try:
        time.sleep(0.3)  # the queryable reaches the client
        pose = BodyPose(np.array([0.61, -0.12, 0.0]), np.array([np.cos(0.4), 0, 0, np.sin(0.4)]))
        ans = request(client, keys.lab_reset, ResetRequest(bodies={"tblock": pose}))
        assert ans["ok"], ans
        pos, quat = node.world.block_pose()
        assert np.allclose(pos, [0.61, -0.12, 0.0], atol=1e-9)
        assert np.allclose(quat, pose.quat, atol=1e-9)
        node.world.step(200)  # it rests there: teleported, not thrown
        pos2, _ = node.world.block_pose()
        assert np.linalg.norm(pos2[:2] - pos[:2]) < 1e-3
        far = BodyPose(np.array([3.0, 0, 0]), pose.quat)
        for bad, needle in [(ResetRequest(q=SCENE.robot.q_init.copy()), "only body poses"),
                            (ResetRequest(bodies={"cube": pose}), "unknown body"),
                            (ResetRequest(bodies={"tblock": far}), "off the table")]:
            ans = request(client, keys.lab_reset, bad)
            assert not ans["ok"] and needle in ans["reason"], ans
        assert np.allclose(node.world.block_pose()[0][:2], pos2[:2])  # refused: nothing moved
    finally:
        node.close()
        client.close()
        router.close()


def test_expert_record_marks_the_run(tmp_path):
    """``realissim-teleop --expert --record``: the twin records the run in the named
    sub-folder and the file ends with success false when the expert gives up (exit 1)."""
    from realissim.protocol.recording import load_recording

    from .conftest import Daemon

    d = Daemon("--record-dir", str(tmp_path))
    s = d.client()
    try:
        d.wait_ready(s)
        proc = subprocess.run(
            [sys.executable, "-m", "realissim.clients.teleop.main", "--connect", d.endpoint,
             "--twin", d.twin, "--expert", "--timeout", "1.5", "--record", "--record-frames",
             "--record-dir", "expert"], capture_output=True, text=True, timeout=300)
    finally:
        s.close()
        d.stop()
    assert proc.returncode == 1, proc.stdout + proc.stderr  # 1.5 s: no success
    assert "recording stopped (success=False)" in proc.stdout, proc.stdout
    files = list((tmp_path / "expert").glob("pusht-*.mcap"))
    assert len(files) == 1, files
    rec = load_recording(files[0])
    assert rec.complete and rec.success is False and rec.metadata["note"] == "expert"
    assert rec.metadata["operator_note"] == "expert" and len(rec) > 60
    assert len(rec.commands) > 10  # the expert's trajectories are in it
