"""The follower: core + fake Franka on simulated time, backends, and the real process."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
import types
import uuid

import numpy as np
import pytest

from realissim.clients.follower.backend import BackendError
from realissim.clients.follower.core import Follower, FollowerConfig, stop_time_bound
from realissim.clients.follower.fake import FakeFranka, FrankaReflex
from realissim.protocol.codec import encode
from realissim.protocol.keys import Keys
from realissim.protocol.limits import DDDQ_MAX, DDQ_MAX, DQ_MAX, Q_MAX, Q_MIN
from realissim.protocol.messages import Event, JointState, RobotMeasured, RobotQ
from realissim.protocol.rate import RateLoop
from realissim.protocol.session import open_session

from .conftest import Collector, free_port

Q0 = np.array([-0.365, 0.3109, -0.0337, -2.5265, 0.0344, 2.8371, 0.3563])  # PushT q_init
DT = 0.001
RATE = 60.0
LATENCY = 0.003  # twin tick -> follower arrival


def smooth_path(seed: int, speed: float = 0.5, ramp: float = 1.0):
    """A random smooth joint path from Q0: sums of sines, peak speed `speed` x the limits."""
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.05, 0.25, (3, 7))
    freq = rng.uniform(0.1, 0.8, (3, 7))
    ph = rng.uniform(0, 2 * np.pi, (3, 7))
    vmax = FollowerConfig().limits()[0]
    amp *= np.minimum(1.0, speed * vmax / (amp * 2 * np.pi * freq).sum(0))[None]

    def q(t: float) -> np.ndarray:
        x = min(max(t / ramp, 0.0), 1.0) if ramp > 0 else 1.0
        env = x * x * (3 - 2 * x)  # starts at rest on Q0
        return Q0 + env * (amp * (np.sin(2 * np.pi * freq * t + ph) - np.sin(ph))).sum(0)

    return q


def stream(path, t0: float, t1: float, seq0: int = 0, mode: str = "online"):
    """Twin robot/q messages of ticks in [t0, t1): (arrival, q, seq, mode, sim_time)."""
    n0, n1 = math.ceil(t0 * RATE - 1e-9), math.ceil(t1 * RATE - 1e-9)
    return [(n / RATE + LATENCY, path(n / RATE), seq0 + i, mode, n / RATE)
            for i, n in enumerate(range(n0, n1))]


class Sim:
    """Core + FakeFranka driven cycle by cycle on simulated time."""

    def __init__(self, q0=Q0, cfg: FollowerConfig | None = None, allow_slow_move: bool = False):
        self.cfg = cfg or FollowerConfig()
        self.core = Follower(q0, self.cfg, allow_slow_move)
        self.fake = FakeFranka(q0, record=True)
        self.k = 0
        self.log: list[tuple[float, str, np.ndarray, np.ndarray]] = []  # t, status, q_m, dq_c

    @property
    def t(self) -> float:
        return self.k * DT

    def run(self, t_end: float, msgs=()) -> None:
        msgs = sorted(msgs, key=lambda m: m[0])
        i = 0
        while self.t <= t_end + 1e-9:
            t = self.t
            while i < len(msgs) and msgs[i][0] <= t + 1e-9:
                arr, q, seq, mode, sim = msgs[i]
                self.core.on_twin(q, seq, arr, mode, sim)
                i += 1
            q_m, _ = self.fake.read()
            q_c, dq_c = self.core.step(t)
            self.fake.command(q_c, dq_c)  # raises FrankaReflex on any broken rule
            self.log.append((t, self.core.status, self.fake.q.copy(), dq_c))
            self.k += 1

    def statuses(self) -> list[str]:
        out: list[str] = []
        for _, s, _, _ in self.log:
            if not out or out[-1] != s:
                out.append(s)
        return out

    def first_time(self, status: str) -> float:
        return next(t for t, s, _, _ in self.log if s == status)

    def status_at(self, t: float) -> str:
        return self.log[int(round(t / DT))][1]


# ---------------------------------------------------------------- the fake enforces libfranka
def test_fake_accepts_rest_and_smooth_motion_and_tracks_with_delay():
    f = FakeFranka(Q0, delay_cycles=2, record=True)
    for k in range(501):
        x = k / 500  # quintic smoothstep: rest to rest, zero acceleration at both ends
        f.command(Q0 + 0.1 * (10 * x**3 - 15 * x**4 + 6 * x**5) * np.ones(7), np.zeros(7))
    assert f.commands == 501 and f.reflex is None
    assert 0 < f.peak["jerk"] < 1 and 0 < f.peak["acceleration"] < 1
    # the measured q lags the command by two cycles
    assert np.array_equal(f.q, f.log[-3][1]) and not np.array_equal(f.q, f.log[-1][1])


def test_fake_first_command_must_be_the_measured_q():
    f = FakeFranka(Q0)
    with pytest.raises(FrankaReflex) as e:
        f.command(Q0 + 1e-3, np.zeros(7))
    assert e.value.rule == "joint_position_motion_generator_start_pose_invalid"
    # the robot stays in reflex until recovered
    with pytest.raises(FrankaReflex, match="reflex mode"):
        f.command(Q0, np.zeros(7))
    f.recover()
    f.command(Q0, np.zeros(7))


@pytest.mark.parametrize("signal_fn, rule", [
    # a 1 mrad step: 1 rad/s in one cycle from rest = 1000 rad/s^2
    (lambda k: Q0 + np.eye(7)[0] * (1e-3 if k >= 1 else 0.0),
     "joint_motion_generator_velocity_discontinuity"),
    # 12 rad/s^2 (limit 15) from rest in one cycle: jerk 12000 rad/s^3 (limit 7500)
    (lambda k: Q0 + np.eye(7)[0] * 12.0 * DT * DT * k * (k + 1) / 2,
     "joint_motion_generator_acceleration_discontinuity"),
])
def test_fake_catches_discontinuities(signal_fn, rule):
    f = FakeFranka(Q0)
    with pytest.raises(FrankaReflex) as e:
        for k in range(10):
            f.command(signal_fn(k), np.zeros(7))
    assert e.value.rule == rule and e.value.joint == 1


def _smooth_to_speed(j: int, v_end: float, n: int) -> list[np.ndarray]:
    """Commands that bring joint j from rest to v_end within jerk/acc limits, then cruise."""
    a_max, j_max = 0.4 * DDQ_MAX[j], 0.4 * DDDQ_MAX[j]
    q, v, a, out = Q0.copy(), 0.0, 0.0, []
    for _ in range(n):
        a = min(a + j_max * DT, a_max) if v < v_end else 0.0
        v = v + a * DT
        q = q.copy()
        q[j] += v * DT
        out.append(q)
    return out


def test_fake_catches_smooth_overspeed_and_position_limit():
    f = FakeFranka(Q0)
    with pytest.raises(FrankaReflex) as e:
        for q in [Q0] + _smooth_to_speed(1, 3.0, 2000):  # joint 2: limit 2.175 rad/s
            f.command(q, np.zeros(7))
    assert e.value.rule == "joint_motion_generator_velocity_limits_violation"
    assert e.value.joint == 2 and abs(e.value.value) >= DQ_MAX[1]
    q_start = Q0.copy()
    q_start[3] = Q_MAX[3] - 0.02  # joint 4 near its upper limit, moving up slowly
    f = FakeFranka(q_start)
    with pytest.raises(FrankaReflex) as e:
        q = q_start.copy()
        for k in range(2000):
            f.command(q, np.zeros(7))
            q = q.copy()
            q[3] += 0.1 * DT * min(1.0, k / 500) ** 3
    assert e.value.rule == "joint_motion_generator_position_limits_violation"
    assert e.value.joint == 4


def test_fake_refuses_to_finish_a_motion_that_is_moving():
    f = FakeFranka(Q0)
    for q in [Q0] + _smooth_to_speed(0, 0.3, 300):
        f.command(q, np.zeros(7))
    with pytest.raises(FrankaReflex) as e:
        f.stop()
    assert e.value.rule == "motion_finished_while_moving"
    g = FakeFranka(Q0)
    for _ in range(5):
        g.command(Q0, np.zeros(7))
    g.stop()  # at rest: fine, and a new motion starts from the same q
    g.command(Q0, np.zeros(7))


def _smooth_start(v: float, T: float):
    """Joint 1 position: smoothstep velocity 0 -> v over T (zero start acceleration), cruise."""
    def p(t: float) -> np.ndarray:
        x = min(t / T, 1.0)
        d = v * T * (x ** 3 - x ** 4 / 2) + v * max(0.0, t - T)
        return Q0 + np.eye(7)[0] * d
    return p


def test_fake_wall_clock_counts_lost_cycles_and_judges_uneven_spacing():
    now = [0.0]
    f = FakeFranka(Q0, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s),
                   max_lost_in_a_row=5)
    assert f.paced
    prof = _smooth_start(0.2, 0.2)
    t_robot = 0.0
    for i in range(400):
        if i in (300, 350):
            now[0] += 3.5 * DT  # the controller stalled: two cycles got no command
        f.read()
        if i:
            t_robot += f.elapsed_cycles * DT
        f.command(prof(t_robot), np.zeros(7))  # where the motion is at the robot's time
    assert f.lost_cycles == 4 and f.reflex is None and f.commands == 400
    now[0] += 7.5 * DT
    with pytest.raises(FrankaReflex) as e:
        f.read()
    assert e.value.rule == "communication_constraints_violation"


# ---------------------------------------------------------------- the schedule
def test_rate_loop_keeps_absolute_time_and_counts_missed_cycles():
    now = [10.0]

    def sleep(s: float) -> None:
        now[0] += s + 0.0003  # every sleep overshoots by 0.3 ms

    r = RateLoop.every(DT, clock=lambda: now[0], sleep=sleep)
    for _ in range(100):
        assert r.wait() == 1
    # no drift: the 100th wake is 0.3 ms after its slot, not 30 ms
    assert abs(now[0] - (10.0 + 100 * DT)) < 0.0004
    now[0] += 3.5 * DT  # a stall: slots 101 and 102 pass while nothing runs
    n = r.wait()
    assert n == 3 and r.missed == 2


# ---------------------------------------------------------------- the core on simulated time
@pytest.mark.parametrize("seed, drop_every", [(0, 0), (1, 0), (2, 0), (11, 7)])
def test_follows_random_smooth_stream_within_limits_and_bound(seed, drop_every):
    path = smooth_path(seed)
    msgs = stream(path, 0.0, 5.0)
    if drop_every:  # the network loses every 7th tick: following goes on, unhurried
        msgs = [m for m in msgs if m[2] < 10 or m[2] % drop_every]
    sim = Sim()
    sim.run(5.0, msgs)
    assert sim.fake.reflex is None and sim.fake.commands == sim.k
    assert sim.statuses() == ["waiting", "following"]
    # engaged after resume_count messages (the first arrives at LATENCY)
    assert sim.first_time("following") <= LATENCY + 5 / RATE + 2 * DT
    err = [np.max(np.abs(q - path(t))) for t, s, q, _ in sim.log if t > 1.0]
    # bound: twin latency + one cycle of robot delay at the path's peak speed, plus 2 mrad
    # of prediction error (a 60 Hz path predicted 50 ms ahead)
    v_peak = 0.5 * np.max(FollowerConfig().limits()[0])
    bound = v_peak * (LATENCY + 2 * DT) + 0.002
    assert max(err) < bound, (max(err), bound)
    # the margins actually used: well inside libfranka's limits
    assert sim.fake.peak["velocity"] < 0.5 and sim.fake.peak["acceleration"] <= 0.5 + 1e-6
    assert sim.fake.peak["jerk"] <= 0.5 + 1e-6


def test_jump_is_refused_without_breaking_limits():
    path = smooth_path(3)
    jumped = lambda t: path(t) + (np.eye(7)[2] * 0.5 if t >= 2.0 else 0.0)  # noqa: E731
    sim = Sim()
    sim.run(4.0, stream(jumped, 0.0, 4.0))
    assert sim.fake.reflex is None
    assert sim.statuses() == ["waiting", "following", "stopping:jump", "stopped:jump"]
    t_jump = 2.0 + LATENCY
    assert abs(sim.first_time("stopping:jump") - t_jump) < 2 * DT
    t_rest = sim.first_time("stopped:jump")
    assert t_rest - t_jump <= stop_time_bound(sim.cfg) + DT
    # the robot never went toward the jumped target: joint 3 stayed near the real path
    q_end = sim.log[-1][2]
    assert abs(q_end[2] - path(t_jump)[2]) < 0.1
    # and stays stopped: the twin is 0.5 rad away
    assert sim.log[-1][1] == "stopped:jump" and np.all(sim.log[-1][3] == 0)


@pytest.mark.parametrize("extrapolate_s", [0.05, 1.0])
def test_stale_stream_stops_within_the_braking_bound(extrapolate_s):
    # extrapolate_s=1.0 keeps the robot moving at speed until the stale stop itself
    cfg = FollowerConfig(extrapolate_s=extrapolate_s)
    path = smooth_path(4, speed=0.9)
    sim = Sim(cfg=cfg)
    sim.run(3.0, stream(path, 0.0, 2.5))
    assert sim.fake.reflex is None
    t_last = (math.ceil(2.5 * RATE) - 1) / RATE + LATENCY
    assert sim.status_at(t_last + cfg.stale_s - 2 * DT) == "following"
    t_stop = sim.first_time("stopping:stale")
    assert t_last + cfg.stale_s < t_stop <= t_last + cfg.stale_s + 2 * DT
    t_rest = sim.first_time("stopped:stale")
    bound = stop_time_bound(cfg)
    assert 0.29 < bound < 0.30  # joint 2: 1.0875/3.75 + 2.5 * 3.75/1875
    assert t_rest <= t_stop + bound + DT
    speed_at_stop = np.max(np.abs(sim.log[int(round(t_stop / DT))][3]))
    if extrapolate_s > cfg.stale_s:
        assert speed_at_stop > 0.3  # this case really braked from speed
    assert sim.statuses()[-2:] == ["stopping:stale", "stopped:stale"]


def test_twin_restart_resumes_only_after_a_fresh_continuous_stream():
    path = smooth_path(5)
    sim = Sim()
    sim.run(2.0, stream(path, 0.0, 1.5))
    assert sim.log[-1][1] == "stopped:stale"
    q_rest = sim.log[-1][2]
    # the twin restarts (seq from 0) where the robot rests, and moves off smoothly
    restart = lambda t: q_rest + (path(t - 2.5 + 1.5) - path(1.5)) * min(1.0, (t - 2.5) / 0.5)  # noqa: E731
    msgs = stream(restart, 2.5, 4.0, seq0=0)
    sim.run(4.0, msgs)
    assert sim.fake.reflex is None
    t_fifth = msgs[4][0]
    assert sim.status_at(msgs[3][0] + DT) == "stopped:stale"  # 4 messages: not yet
    t_follow = next(t for t, st, _, _ in sim.log if st == "following" and t > 2.0)
    assert t_fifth <= t_follow <= t_fifth + 2 * DT
    assert sim.log[-1][1] == "following"


def test_restart_far_away_or_with_gaps_never_resumes():
    path = smooth_path(6)
    sim = Sim()
    sim.run(2.0, stream(path, 0.0, 1.5))
    far = lambda t: path(1.5) + 0.3 * np.eye(7)[0]  # noqa: E731
    sim.run(3.0, stream(far, 2.1, 3.0, seq0=0))
    assert sim.log[-1][1] == "stopped:stale"
    # near again, but every other tick is missing: not continuous
    near = [m for m in stream(lambda t: sim.log[-1][2], 3.1, 4.0, seq0=1000) if m[2] % 2 == 0]
    sim.run(4.0, near)
    assert sim.log[-1][1] == "stopped:stale" and sim.fake.reflex is None


def test_offline_mode_stops_and_online_resumes():
    path = smooth_path(7)
    sim = Sim()
    sim.run(2.0, stream(path, 0.0, 1.5) + stream(path, 1.5, 2.0, seq0=90, mode="offline"))
    assert sim.statuses() == ["waiting", "following", "stopping:offline", "stopped:offline"]
    assert abs(sim.first_time("stopping:offline") - (1.5 + LATENCY)) < 2 * DT
    # online again, from where the robot rests (e.g. the twin was reset to it)
    q_rest = sim.log[-1][2]
    msgs = stream(lambda t: q_rest, 2.0, 3.0, seq0=120)
    sim.run(3.0, msgs)
    assert sim.fake.reflex is None
    assert sim.statuses()[-1] == "following"
    assert abs(next(t for t, st, _, _ in sim.log if st == "following" and t > 2.0)
               - msgs[4][0]) < 2 * DT


def test_out_of_limit_and_undecodable_targets_stop_the_robot():
    path = smooth_path(8)
    bad = lambda t: path(t) if t < 1.0 else np.where(np.arange(7) == 5, Q_MIN[5] - 0.1, path(t))  # noqa: E731
    sim = Sim()
    sim.run(2.0, stream(bad, 0.0, 2.0))
    assert sim.statuses() == ["waiting", "following", "stopping:limit", "stopped:limit"]
    assert sim.fake.reflex is None
    sim2 = Sim()
    sim2.run(1.0, stream(path, 0.0, 1.0))
    sim2.core.reject("robot/q: field 'q' has shape 6, expected 7", sim2.t)
    sim2.run(1.5, stream(path, 1.0, 1.5, seq0=60))
    assert "stopping:invalid" in sim2.statuses()


def test_far_robot_refuses_unless_a_slow_move_is_allowed():
    q_far = Q0 + np.array([0.4, -0.3, 0.0, 0.2, 0.0, 0.0, 0.3])
    hold = lambda t: Q0  # noqa: E731
    sim = Sim(q0=q_far)
    sim.run(1.0, stream(hold, 0.0, 1.0))
    assert sim.statuses() == ["waiting", "stopped:far"]
    assert np.allclose(sim.log[-1][2], q_far)
    slow = Sim(q0=q_far, allow_slow_move=True)
    slow.run(8.0, stream(hold, 0.0, 8.0))
    assert slow.fake.reflex is None
    assert slow.statuses() == ["waiting", "slow_move", "following"]
    v_slow = FollowerConfig().limits(slow=True)[0]
    dq_slow = np.array([dq for _, s, _, dq in slow.log if s == "slow_move"])
    assert np.all(np.abs(dq_slow) <= v_slow + 1e-9)
    assert np.max(np.abs(slow.log[-1][2] - Q0)) < 1e-3


def test_shutdown_brakes_to_rest_and_never_resumes():
    path = smooth_path(9, speed=0.8)
    sim = Sim()
    sim.run(2.0, stream(path, 0.0, 2.0))
    sim.core.request_stop("shutdown", "test", sim.t)
    sim.run(3.0, stream(path, 2.0, 3.0, seq0=120))
    assert sim.statuses()[-2:] == ["stopping:shutdown", "stopped:shutdown"]
    sim.fake.stop()  # libfranka accepts the finish: the command is at rest
    assert sim.fake.reflex is None


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="velocity_scale"):
        FollowerConfig(velocity_scale=1.5)
    with pytest.raises(ValueError, match="resume_count"):
        FollowerConfig(resume_count=0)
    with pytest.raises(ValueError, match="joint 4"):
        Follower(np.where(np.arange(7) == 3, 0.5, Q0))


# ---------------------------------------------------------------- backends
def test_franka_backend_needs_pylibfranka_and_refuses_franky(monkeypatch):
    from realissim.clients.follower import franka

    monkeypatch.setitem(sys.modules, "pylibfranka", None)  # import fails
    with pytest.raises(BackendError, match="pip install pylibfranka"):
        franka.FrankaBackend("172.16.0.2")
    monkeypatch.setitem(sys.modules, "franky", types.ModuleType("franky"))
    with pytest.raises(BackendError, match="franky"):
        franka.FrankaBackend("172.16.0.2")


def test_missing_pylibfranka_is_reported_before_connecting():
    # pylibfranka made unimportable in the child, installed here or not (no skip); nothing
    # listens on the endpoint: a network wait would end in "no Zenoh router"
    code = ("import runpy, sys; sys.modules['pylibfranka'] = None; "
            "runpy.run_module('realissim.clients.follower.main', run_name='__main__')")
    r = subprocess.run([sys.executable, "-c", code, "--franka", "172.16.0.2", "--connect",
                        f"tcp/127.0.0.1:{free_port()}", "--wait", "forever"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stderr
    assert "pip install pylibfranka" in r.stderr and "Zenoh" not in r.stderr


@pytest.fixture()
def router():
    import zenoh

    from realissim.protocol.session import make_config

    port = free_port()
    r = zenoh.open(make_config("router", listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        yield f"tcp/127.0.0.1:{port}"
    finally:
        r.close()


def test_lab_backend_over_zenoh(router):
    from realissim.clients.follower.lab import LabBackend

    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    lab_side = open_session("client", connect=[router])
    ours = open_session("client", connect=[router])
    try:
        with pytest.raises(BackendError, match="lab/robot/state"):
            LabBackend(ours, keys, wait_s=0.3)
        cmds = Collector(lab_side, keys.lab_robot_cmd, JointState.decode)
        pub = lab_side.declare_publisher(keys.lab_robot_state)
        alive = threading.Event()
        alive.set()

        def publish() -> None:
            k = 0
            while alive.is_set():
                pub.put(JointState(k, time.time(), Q0 + 0.01, np.zeros(7)).encode())
                k += 1
                time.sleep(0.005)

        th = threading.Thread(target=publish, daemon=True)
        th.start()
        lab = LabBackend(ours, keys, wait_s=5.0, stale_s=0.3)
        q, dq = lab.read()
        assert np.allclose(q, Q0 + 0.01) and np.allclose(dq, 0)
        for _ in range(3):
            lab.command(Q0 + 0.02, np.ones(7) * 0.1)
        got = cmds.wait_for(lambda m: m.seq == 2, timeout=5.0)
        assert np.allclose(got.q, Q0 + 0.02) and np.allclose(got.dq, 0.1)
        alive.clear()
        th.join()
        time.sleep(0.5)
        with pytest.raises(BackendError, match="old"):
            lab.read()
        lab.stop()
        cmds.close()
    finally:
        lab_side.close()
        ours.close()


def test_cli_rejects_bad_options_before_touching_the_network():
    from realissim.clients.follower.main import main

    assert main(["--fake", "--fake-q", "1,2,3"]) == 2
    assert main(["--fake", "--velocity-scale", "2"]) == 2
    assert main(["--fake", "--publish-hz", "5000"]) == 2


# ---------------------------------------------------------------- the real process
def test_follower_process_follows_stops_when_stale_and_exits_on_sigterm(router):
    twin = f"t{uuid.uuid4().hex[:8]}"
    keys = Keys(twin)
    s = open_session("client", connect=[router])
    measured = Collector(s, keys.robot_measured, RobotMeasured.decode)
    events = Collector(s, keys.events, Event.decode)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log_path = f"/tmp/follower-{twin}.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "realissim.clients.follower.main", "--fake", "--connect",
             router, "--twin", twin, "--publish-hz", "200"],
            stdout=log, stderr=subprocess.STDOUT, env=env)
    pub = s.declare_publisher(keys.robot_q, express=True)
    path = smooth_path(10, speed=0.3, ramp=0.5)
    try:
        t0 = time.monotonic()
        seq = 0
        stop_at = None
        sent: list[tuple[float, np.ndarray]] = []
        while True:
            t = time.monotonic() - t0
            if proc.poll() is not None:
                raise AssertionError("follower exited early:\n" + open(log_path).read()[-3000:])
            if stop_at is None:
                following = [m for m in measured.snapshot() if m.status == "following"]
                if len(following) > 400:  # 2 s of following at 200 Hz
                    stop_at = t
                    break
                if t > 30:
                    raise AssertionError("follower never followed:\n"
                                         + open(log_path).read()[-3000:])
            q = path(seq / RATE)
            pub.put(RobotQ(seq, time.time(), seq / RATE, q).encode())
            sent.append((time.monotonic(), q))
            seq += 1
            time.sleep(max(0.0, t0 + seq / RATE - time.monotonic()))
        # it followed: the measured q close to what the twin sent around then
        follow = [m for m in measured.snapshot() if m.status == "following"][-200:]
        errs = [m.tracking_error for m in follow]
        assert max(errs) < 0.05, max(errs)
        assert np.max(np.abs(follow[-1].q - sent[-1][1])) < 0.05
        # silence: it must stop on its own within stale + braking bound (+ scheduling slack)
        cfg = FollowerConfig()
        m = measured.wait_for(lambda m: m.status == "stopped:stale",
                              timeout=cfg.stale_s + stop_time_bound(cfg) + 3.0)
        # what it measured lags the resting command by two cycles: the last of the braking
        assert np.max(np.abs(m.dq)) < 0.02
        time.sleep(0.2)
        last = measured.latest()
        assert last.status == "stopped:stale" and np.all(last.dq == 0)
        # undecodable twin messages (a version that is an array, a bool, a float): each a
        # rejection with a reason, never a traceback; a flood is counted, not logged per line
        good = RobotQ(seq, time.time(), seq / RATE, path(seq / RATE)).to_wire()
        for v in (np.array([1]), True, 1.0):
            pub.put(encode({**good, "v": v}))
        events.wait_for(lambda e: e.kind == "rejected" and "'v' must be an integer" in e.reason,
                        timeout=5.0)
        for _ in range(300):
            pub.put(b"\x93garbage")
        report = events.wait_for(lambda e: e.kind == "suppressed", timeout=10.0)
        assert report.detail["suppressed"]["rejected"] > 0
        assert proc.poll() is None and measured.latest().status.startswith("stopped")
        ev = [e for e in events.snapshot() if e.kind == "follower"]
        changes = [e.detail.get("status") for e in ev if "previous" in e.detail]
        assert changes[:3] == ["following", "stopping:stale", "stopped:stale"]
        # presence
        replies = list(s.liveliness().get(keys.alive_all, timeout=2.0))
        assert any(str(r.ok.key_expr).endswith("alive/follower/0") for r in replies if r.ok)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=15)
        assert rc == 0, open(log_path).read()[-3000:]
        final = events.wait_for(lambda e: "missed" in e.detail, timeout=5.0)
        assert final.detail["cycles"] > 2000
        out = open(log_path).read()
        assert "Traceback" not in out, out[-3000:]
        assert out.count("rejected: ") <= 25, "every rejection was logged: the log floods"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        measured.close()
        events.close()
        s.close()


def test_follower_process_refuses_a_far_robot_unless_a_slow_move_is_allowed(router):
    twin = f"t{uuid.uuid4().hex[:8]}"
    keys = Keys(twin)
    s = open_session("client", connect=[router])
    measured = Collector(s, keys.robot_measured, RobotMeasured.decode)
    events = Collector(s, keys.events, Event.decode)
    pub = s.declare_publisher(keys.robot_q, express=True)
    far = ",".join(f"{x:.4f}" for x in Q0 + np.array([0.3, 0, 0, 0, 0, 0, 0]))
    base = [sys.executable, "-m", "realissim.clients.follower.main", "--fake", "--connect",
            router, "--twin", twin, f"--fake-q={far}"]
    procs = []
    try:
        for extra in ([], ["--allow-slow-move"]):
            procs.append(subprocess.Popen(base + extra, stdin=subprocess.DEVNULL,
                                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                          env=dict(os.environ, PYTHONUNBUFFERED="1")))
            if not extra:
                # no tty to ask on: it refuses once the twin's q is known
                seq, t0 = 0, time.monotonic()
                while procs[0].poll() is None and time.monotonic() - t0 < 30:
                    pub.put(RobotQ(seq, time.time(), seq / RATE, Q0).encode())
                    seq += 1
                    time.sleep(1 / RATE)
                out = procs[0].communicate(timeout=10)[0].decode()
                assert procs[0].returncode == 3, out
                ev = events.wait_for(lambda e: "refusing" in e.reason, timeout=5.0)
                assert ev.level == "error" and "--allow-slow-move" in ev.reason
                assert not measured.snapshot()  # it never drove the robot
        seq, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < 40:
            pub.put(RobotQ(seq, time.time(), seq / RATE, Q0).encode())
            seq += 1
            time.sleep(1 / RATE)
            st = {m.status for m in measured.snapshot()}
            if "following" in st:
                break
        assert {"slow_move", "following"} <= {m.status for m in measured.snapshot()}
        # it switches to following within near_rad (0.05 rad) of the twin, then closes the gap
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10 and np.max(np.abs(measured.latest().q - Q0)) >= 0.01:
            pub.put(RobotQ(seq, time.time(), seq / RATE, Q0).encode())
            seq += 1
            time.sleep(1 / RATE)
        assert np.max(np.abs(measured.latest().q - Q0)) < 0.01
        assert measured.latest().status == "following"
        procs[1].send_signal(signal.SIGTERM)
        out = procs[1].communicate(timeout=15)[0].decode()
        assert procs[1].returncode == 0, out
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        measured.close()
        events.close()
        s.close()


def test_loop_with_a_paced_fake_absorbs_stalls_and_finishes_at_rest():
    from collections import deque

    from realissim.clients.follower.loop import run

    now = [0.0]
    clock = lambda: now[0]  # noqa: E731
    fake = FakeFranka(Q0, clock=clock, sleep=lambda s: now.__setitem__(0, now[0] + s),
                      max_lost_in_a_row=10)
    core = Follower(Q0)
    inbox: deque = deque()
    path = smooth_path(12)
    msgs = stream(path, 0.0, 4.0)
    k = [0, 0]

    def on_cycle(t, q, dq, c) -> None:
        k[0] += 1
        if k[0] % 500 == 0:
            now[0] += 3.5 * DT  # the process stalled: two robot cycles get no command
        while k[1] < len(msgs) and msgs[k[1]][0] <= now[0]:
            arr, q_t, seq, mode, sim = msgs[k[1]]
            inbox.append(("q", RobotQ(seq, 0.0, sim, q_t, mode), arr))
            k[1] += 1

    stats = run(core, fake, inbox, lambda: now[0] > 3.0, on_cycle, clock=clock)
    assert stats.missed == fake.lost_cycles == 2 * (stats.cycles // 500)
    assert stats.missed >= 10
    fake.stop()  # libfranka would accept the finish: the command is at rest
    assert fake.reflex is None
    assert core.status == "stopped:shutdown"
    assert 3.0 < now[0] < 3.0 + stop_time_bound(core.cfg) + 0.05


def test_twin_driving_into_a_joint_limit_leaves_the_robot_inside_the_margin():
    q_start = Q0.copy()
    q_start[3] = -0.4  # joint 4: upper limit -0.0698
    top = Q_MAX[3] - 0.003  # the twin goes almost to the limit, and stops dead there

    def path(t: float) -> np.ndarray:  # 0.4 rad/s from t = 0.2 s, then a dead stop
        q = q_start.copy()
        q[3] = min(-0.4 + 0.4 * max(t - 0.2, 0.0), top)
        return q

    cfg = FollowerConfig()
    sim = Sim(q0=q_start, cfg=cfg)
    sim.run(2.0, stream(path, 0.0, 2.0))
    assert sim.fake.reflex is None
    q4 = np.array([q[3] for _, _, q, _ in sim.log])
    assert q4.max() <= Q_MAX[3] - 0.5 * cfg.limit_margin_rad
    # it went exactly as far as allowed and still follows (the twin may come back)
    assert abs(q4[-1] - (Q_MAX[3] - cfg.limit_margin_rad)) < 1e-4
    assert sim.statuses() == ["waiting", "following"]


# ---------------------------------------------------------------- adversarial property test
def adversarial_run(seed: int, seconds: float, cfg: FollowerConfig) -> dict:
    """An adversarial twin stream at 60 Hz through core + fake at 1 kHz, multi-joint.

    The twin chases random targets (half of them within 0.1 rad of a joint limit) at up to
    12 rad/s, freezes for 30-400 ms, jumps, sends NaN, out-of-limit and offline messages,
    and restarts where the robot rests so following resumes. Any libfranka rule the fake
    enforces raises FrankaReflex; the run also reports the closest approach to the limits.
    """
    rng = np.random.default_rng(seed)
    lo, hi = Q_MIN + 0.002, Q_MAX - 0.002
    q0 = rng.uniform(Q_MIN + 0.3, Q_MAX - 0.3)
    core = Follower(q0, cfg, allow_slow_move=True)
    fake = FakeFranka(q0)
    tw, target, speed = q0.copy(), q0.copy(), 1.0
    seq, next_tick, freeze_until = 0, 0.0, -1.0
    closest = math.inf
    states: set[str] = set()
    for k in range(int(seconds / DT)):
        t = k * DT
        if t >= next_tick:
            next_tick += 1.0 / RATE
            if t >= freeze_until:
                r, mode, q_msg = rng.random(), "online", None
                if r < 0.02:  # a target near the limits, joint by joint
                    near_lo = rng.random(7) < 0.5
                    target = np.where(near_lo, rng.uniform(lo, lo + 0.1), rng.uniform(hi - 0.1, hi))
                    speed = rng.uniform(0.5, 12.0)
                elif r < 0.03:
                    target, speed = rng.uniform(lo, hi), rng.uniform(0.5, 12.0)
                elif r < 0.035:
                    freeze_until = t + rng.uniform(0.03, 0.4)
                elif r < 0.04:
                    tw = np.clip(tw + rng.uniform(-0.5, 0.5, 7), Q_MIN, Q_MAX)  # a jump
                elif r < 0.043:
                    q_msg = np.full(7, np.nan)
                elif r < 0.045:
                    q_msg = np.where(rng.random(7) < 0.3, Q_MAX + 0.2, tw)
                elif r < 0.047:
                    mode = "offline"
                elif r < 0.05:
                    seq += int(rng.integers(2, 5))  # lost ticks
                elif r < 0.055 or (core.state in ("stopped", "waiting") and r < 0.2):
                    tw, target, seq = fake.q.copy(), fake.q.copy(), 0  # twin restart at the robot
                tw = np.clip(tw + np.clip(target - tw, -speed / RATE, speed / RATE), Q_MIN, Q_MAX)
                core.on_twin(tw.copy() if q_msg is None else q_msg, seq, t + LATENCY, mode, t)
                seq += 1
        fake.read()
        q_c, dq_c = core.step(t)
        fake.command(q_c, dq_c)  # raises FrankaReflex on any broken rule
        closest = min(closest, float(np.min(q_c - Q_MIN)), float(np.min(Q_MAX - q_c)))
        states.add(core.state)
    return {"peak": dict(fake.peak), "closest": closest, "states": states}


ADVERSARIAL_S = float(os.environ.get("REALISSIM_FOLLOWER_SOAK_S", "15"))


@pytest.mark.parametrize("seed, scales", [
    (0, (0.5, 0.5, 0.5)), (1, (0.5, 0.5, 0.5)), (2, (0.5, 0.5, 0.5)), (3, (0.5, 0.5, 0.5)),
    (4, (0.9, 0.9, 0.9)), (5, (0.9, 0.9, 0.9)), (6, (0.9, 0.3, 0.2)), (8, (0.2, 0.9, 0.9)),
])
def test_adversarial_multi_joint_streams_never_break_a_franka_limit(seed, scales):
    # 8 runs x 15 s at 1 kHz (~10 s of CPU); REALISSIM_FOLLOWER_SOAK_S=300 for a soak
    sv, sa, sj = scales
    cfg = FollowerConfig(velocity_scale=sv, acceleration_scale=sa, jerk_scale=sj)
    res = adversarial_run(seed, ADVERSARIAL_S, cfg)  # a FrankaReflex fails the test
    # it really followed and really stopped, near the limits
    assert {"following", "stopping", "stopped"} <= res["states"], res["states"]
    assert res["closest"] >= 0.5 * cfg.limit_margin_rad - 1e-9, res["closest"]
    # the stream did drive it to the limits (a coverage check on the adversary's seed)
    assert res["closest"] < 0.05, res["closest"]
    # the configured scales hold (the braking profile and following alike)
    peak = res["peak"]
    assert peak["velocity"] <= sv + 1e-6 and peak["acceleration"] <= sa + 1e-6
    assert peak["jerk"] <= sj + 1e-6


def test_scales_without_a_margin_to_franka_limits_are_refused():
    from realissim.clients.follower.core import MAX_SCALE

    for name in ("velocity_scale", "acceleration_scale", "jerk_scale"):
        with pytest.raises(ValueError, match=f"'{name}' must lie in \\(0, {MAX_SCALE}\\]"):
            FollowerConfig(**{name: 1.0})
    FollowerConfig(velocity_scale=MAX_SCALE, acceleration_scale=MAX_SCALE, jerk_scale=MAX_SCALE)
