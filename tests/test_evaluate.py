"""Offline evaluation on the batched core: batching changes nothing, holding still never wins,
failure states come back exactly, reports hold one point per policy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from realissim.policy.kinematics import PandaKinematics, polyline
from realissim.protocol.limits import Q_MAX, Q_MIN
from realissim.protocol.poses import yaw_from_quat
from realissim.twind.core import build, load_state
from realissim.twind.eval_cli import load_starts
from realissim.twind.evaluate import (
    Chunk,
    EvalConfig,
    HoldStill,
    episodes_for,
    evaluate,
    save_failures,
    wilson,
)
from realissim.twind.scene import load_scene
from realissim.twind.twin import Twin

SCENE = load_scene("pusht")


@pytest.fixture(scope="module")
def model():
    return build(SCENE)


class Pusher:
    """A deterministic scripted policy: from each world's first state it plans one push
    through the block along +y (offset by the world's seed), sent as one 4 s chunk, so the
    pusher hits the block in every episode (contacts make batching mistakes visible)."""

    period = 10

    def __init__(self, kin):
        self.kin = kin

    def reset(self, nworld, seeds):
        self.offsets = [np.random.default_rng(s).uniform(-0.01, 0.01) for s in seeds]
        self.sent = [False] * nworld

    def act(self, states):
        out = []
        for w, s in enumerate(states):
            if s is None or self.sent[w]:
                out.append(None)
                continue
            self.sent[w] = True
            bx, by = s.bodies.pos[0, :2] + [self.offsets[w], 0.0]
            tips = polyline([s.ee_pos, [bx, by - 0.20, 0.06], [bx, by - 0.20, 0.0125],
                             [bx, by - 0.05, 0.0125]], 48)
            q = np.clip(self.kin.solve_path(tips, s.q), Q_MIN, Q_MAX)
            out.append(Chunk(np.column_stack([q, np.linspace(0, 0.5, len(q))]), 4.0, "push"))
        return out


STARTS = [(0.50, 0.05, 0.1), (0.58, -0.06, -0.25), (0.46, 0.10, 0.3)]


@pytest.fixture(scope="module")
def kin(model):
    return PandaKinematics.from_scene(SCENE)


def test_batching_does_not_change_outcomes(model, kin):
    eps = episodes_for(STARTS, 2, seed=5)
    cfg = EvalConfig(max_sim_s=4.5, stuck_s=2.0)
    one = evaluate(model, Pusher(kin), eps, nworld=1, config=cfg)
    many = evaluate(model, Pusher(kin), eps, nworld=8, config=cfg)
    assert [o.__dict__ for o in one.outcomes] == [o.__dict__ for o in many.outcomes]
    assert len(one.failures) == len(many.failures)
    for a, b in zip(one.failures, many.failures):
        assert np.array_equal(a, b)
    # the pushes really moved the blocks: every episode ended elsewhere than it began
    for o in one.outcomes:
        x, y, yaw = STARTS[o.start]
        start_err = np.linalg.norm(np.array([x, y]) - [0.55, 0.10])
        start_yaw = abs(np.degrees(yaw) - 45.0)
        assert abs(o.pos_err - start_err) > 0.005 or abs(o.yaw_err_deg - start_yaw) > 1.0, o


def test_holding_still_never_succeeds_and_its_stuck_states_reload_exactly(model, tmp_path):
    eps = episodes_for(STARTS, 1)
    res = evaluate(model, HoldStill(), eps, nworld=3,
                   config=EvalConfig(max_sim_s=1.5, stuck_s=0.5))
    s = res.summary()
    assert s["success"]["k"] == 0 and s["progress_success"]["k"] == 0
    assert s["success"]["wilson95"][0] == 0.0 and s["success"]["wilson95"][1] > 0.3
    assert all(o.stuck for o in res.outcomes) and len(res.failures) == 3
    path = tmp_path / "failures.npz"
    assert save_failures(model, res, path) == 3
    back = load_state(model, path)
    assert np.array_equal(back.physics.get_exact(), np.array(res.failures))
    # a twin started from failure state k starts exactly there
    for k in range(3):
        twin = Twin(SCENE, mode="offline")
        twin.load(path, k)
        assert np.array_equal(twin.physics.get_exact()[0], res.failures[k])
        first = twin.tick_preview().state
        assert np.array_equal(first.bodies.pos, back.observe().body_pos[k])


class ClaimsDone:
    """Holds still but claims progress 1 in its first chunk; counts its calls per world."""

    period = 6

    def __init__(self, horizon: float):
        self.horizon, self.calls = horizon, []

    def reset(self, nworld, seeds):
        self.calls = []

    def act(self, states):
        self.calls.append([s is not None for s in states])
        return [None if s is None else
                Chunk(np.column_stack([np.tile(s.q_des, (32, 1)), np.ones(32)]), self.horizon,
                      "claims") for s in states]


@pytest.mark.parametrize("finish", [True, False])
def test_a_policy_past_its_progress_runs_its_last_chunk_out_before_scoring(model, finish):
    """As on the robot, where the runner stops asking but the twin runs the chunk it was sent
    to its end: no more calls for that world, scored after the chunk and settle_s."""
    pol = ClaimsDone(horizon=1.0)
    cfg = EvalConfig(max_sim_s=5.0, settle_s=0.3, finish_chunk=finish)
    res = evaluate(model, pol, episodes_for(STARTS[:1], 1), nworld=1, config=cfg)
    o = res.outcomes[0]
    assert o.progress_success and not o.success
    # the first chunk's progress passes at once, so that call is the only one
    assert [c for c in pol.calls if any(c)] == [[True]]
    if finish:
        assert o.sim_time == pytest.approx(1.0 + 0.3, abs=3 * model.dt)  # tick rounding
    else:
        assert o.sim_time < 0.1


def test_episodes_that_stop_short_are_saved_with_save_short(model, tmp_path):
    """A policy that claims done off the goal: its end states are kept as 'short' failures
    only when asked, and they reload as the exact states the episodes ended in."""
    eps = episodes_for(STARTS, 1)
    plain = evaluate(model, ClaimsDone(horizon=0.5), eps, nworld=3,
                     config=EvalConfig(max_sim_s=3.0))
    assert plain.failures == []
    res = evaluate(model, ClaimsDone(horizon=0.5), eps, nworld=3,
                   config=EvalConfig(max_sim_s=3.0, save_short=True))
    assert all(o.progress_success and not o.success and not o.stuck for o in res.outcomes)
    assert [f["kind"] for f in res.failure_info] == ["short"] * 3
    assert sorted(f["start"] for f in res.failure_info) == [0, 1, 2]
    for f, o in zip(sorted(res.failure_info, key=lambda f: f["start"]), res.outcomes):
        assert f["sim_time"] == pytest.approx(o.sim_time)
    path = tmp_path / "short.npz"
    assert save_failures(model, res, path) == 3
    assert np.array_equal(load_state(model, path).physics.get_exact(), np.array(res.failures))


def test_wilson_interval():
    lo, hi = wilson(57, 100)
    assert lo == pytest.approx(0.472, abs=1e-3) and hi == pytest.approx(0.662, abs=1e-3)
    assert wilson(0, 20)[0] == 0.0 and wilson(20, 20)[1] == 1.0


def test_shipped_starts_and_cli_report(tmp_path):
    starts = load_starts("pusht")
    assert len(starts) == 20
    mine = np.array(load_starts("pusht-mine"))  # failure mining's starts: none of them
    assert len(mine) == 60
    d = mine[:, None] - np.array(starts)[None]
    same = (np.abs(d[..., :2]).sum(-1) < 1e-3) & (np.abs(np.angle(np.exp(1j * d[..., 2]))) < 0.02)
    assert not same.any()
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "eval", "--policy", "hold",
                        "--policy", "hold", "--repeats", "1", "--envs", "20",
                        "--max-sim-s", "0.5", "--out", str(tmp_path), "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "report.json").read_text())
    assert len(doc["policies"]) == 2
    for p in doc["policies"]:
        assert p["summary"]["episodes"] == 20 and len(p["outcomes"]) == 20
        lo, hi = p["summary"]["success"]["wilson95"]
        assert lo == 0.0 and 0.1 < hi < 0.2
    assert (tmp_path / "report.png").stat().st_size > 1000
    bad = tmp_path / "bad.starts"
    bad.write_text("starts: [[0.5, 0.1]]\n")
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "eval", "--starts", str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "starts[0] must be [x, y, yaw_deg]" in r.stderr
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "eval", "--stop-progress",
                        "0"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--stop-progress 0.0 must lie in (0, 1]" in r.stderr
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "eval", "--save-short"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--save-short needs --save-failures FILE" in r.stderr
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "eval", "--latency-ms",
                        "500"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--latency-ms 500.0 must lie in [0, the period 500 ms)" \
        in r.stderr


def test_a_late_chunk_starts_late_without_the_waypoints_due_on_the_way(model):
    from realissim.twind.core import make_state
    from realissim.twind.evaluate import _Delay

    st = make_state(model, 2)
    delay = _Delay(2.5 * model.dt, model.dt)  # seen on the 3rd tick, sent after 2
    m, h = 32, 1.0
    w = np.column_stack([np.tile(SCENE.robot.q_init, (m, 1)) + np.linspace(0, 0.1, m)[:, None],
                         np.linspace(0, 1, m)])
    delay.send(5, np.array([1]), w[None], h)
    for tick in (5, 6, 7):
        delay.arrive(st, tick)
        assert st.traj.m[1] == 0 and delay.due(8) and not delay.due(tick)
    delay.arrive(st, 8)
    skip = round(2 * model.dt / (h / m))  # the runner's: ticks gone by x tick / waypoint
    assert skip == 1 and st.traj.m[1] == m - skip and not delay.pending
    assert np.array_equal(st.traj.waypoints[1, : m - skip], w[skip:])
    assert st.traj.horizon[1] == pytest.approx(h * (m - skip) / m) and st.traj.m[0] == 0
    now = _Delay(0.0, model.dt)
    now.send(3, np.array([0]), w[None], h)
    assert now.due(3)
    now.arrive(st, 3)
    assert st.traj.m[0] == m  # no latency: the whole chunk, at once


def test_twind_serves_failure_states_and_resets_to_them_by_index(model, tmp_path):
    from realissim.protocol import request
    from realissim.protocol.messages import ResetRequest, State

    from .conftest import Collector, Daemon

    res = evaluate(model, HoldStill(), episodes_for(STARTS, 1), nworld=3,
                   config=EvalConfig(max_sim_s=1.0, stuck_s=0.3))
    path = tmp_path / "failures.npz"
    assert save_failures(model, res, path) == 3
    saved = load_state(model, path).observe()
    d = Daemon("--start-from", str(path), "--start-index", "2", "--mode", "offline")
    s = d.client()
    try:
        states = Collector(s, d.keys.state, State.decode)
        first = min(states.wait_for(lambda m: True, timeout=60) and states.snapshot(),
                    key=lambda m: m.seq)
        # offline, nothing acts on the block: it rests where it was saved (settling by µm)
        assert np.abs(first.bodies.pos - saved.body_pos[2]).max() < 1e-4
        ans = request(s, d.keys.ctl_reset, ResetRequest(start=1))
        assert ans["ok"], ans
        assert ans["seq"] >= first.seq  # seq goes on
        assert np.array_equal(np.asarray(ans["body_pos"]), saved.body_pos[1])
        assert np.array_equal(np.asarray(ans["q"]), saved.q[1])
        bad = request(s, d.keys.ctl_reset, ResetRequest(start=7))
        assert bad["ok"] is False and "out of range" in bad["reason"]
        states.close()
    finally:
        s.close()
        assert d.stop() == 0, d.output()[-2000:]


def test_the_expert_demonstrates_from_each_saved_failure_state(model, tmp_path):
    """The augmentation loop: stuck states of one eval -> `twind serve --start-from` ->
    `realissim-teleop --expert --from-starts --record` -> one demo per state, starting there."""
    import json

    from realissim.clients.teleop.main import main as teleop_main
    from realissim.protocol import request
    from realissim.protocol.recording import load_recording

    from .conftest import Daemon

    res = evaluate(model, HoldStill(), episodes_for(STARTS[:2], 1), nworld=2,
                   config=EvalConfig(max_sim_s=1.0, stuck_s=0.3))
    path = tmp_path / "stuck.npz"
    assert save_failures(model, res, path) == 2
    # the arm away from home in the saved states, so that "starts there" can tell it apart
    # from a teleport home
    st = load_state(model, path)
    for k in range(2):
        st.reset_world(k, q=SCENE.robot.q_init + np.array([0.12, 0, 0, 0, 0, 0.1, 0]))
    st.save(path)
    saved = load_state(model, path).observe()
    assert np.abs(saved.q - SCENE.robot.q_init).max() > 0.1
    d = Daemon("--start-from", str(path), "--mode", "offline", "--record-dir", str(tmp_path))
    out = tmp_path / "virtual.json"
    try:
        s = d.client()
        d.wait_ready(s)
        assert request(s, d.keys.info, None)["starts"] == 2
        args = ["--connect", d.endpoint, "--twin", d.twin, "--expert", "--from-starts"]
        assert teleop_main(args + ["--episodes", "3"]) == 2  # more than the twin holds
        rc = teleop_main(args + ["--record", "virtual", "--timeout", "40", "--json", str(out)])
        s.close()
    finally:
        assert d.stop() == 0, d.output()[-2000:]
    rep = json.loads(out.read_text())
    assert rep["episodes"] == 2 and rc == (0 if rep["successes"] == 2 else 1)
    files = sorted((tmp_path / "virtual").glob("*.mcap"))
    assert [str(f) for f in files] == [r["recording"] for r in rep["runs"]]
    for k, f in enumerate(files):
        rec = load_recording(f)
        assert rec.success is rep["runs"][k]["success"]
        # each demo starts where the policy got stuck, arm included (not teleported home)
        assert np.abs(rec.body_pos[0, 0] - saved.body_pos[k, 0]).max() < 1e-3
        assert np.abs(rec.q[0] - saved.q[k]).max() < 1e-3
    plain = Daemon("--mode", "offline")
    try:
        plain.wait_ready(plain.client())
        assert teleop_main(["--connect", plain.endpoint, "--twin", plain.twin, "--expert",
                            "--from-starts"]) == 2  # a twin without start states
    finally:
        plain.stop()


def test_the_expert_as_a_policy_reaches_its_known_rate(model):
    """The scripted expert, wrapped as a batched policy on 20 worlds of the core, succeeds
    as often as it does on its own in-process Twin (test_expert: >= 90 % over random
    starts); holding still never does."""
    from realissim.policy.batched import ExpertPolicy
    from realissim.twind.describe import describe_scene

    eps = episodes_for(load_starts("pusht"), 1)
    res = evaluate(model, ExpertPolicy(describe_scene(SCENE)), eps, nworld=20,
                   config=EvalConfig(max_sim_s=60.0))
    s = res.summary()["success"]
    assert s["n"] == 20
    assert s["wilson95"][1] >= 0.9 and s["rate"] >= 0.8, res.summary()
    assert all(o.sim_time < 60.0 for o in res.outcomes if o.success)


def test_deciding_while_the_device_steps_changes_no_outcome(model, monkeypatch):
    # with chunks a tick late (the runner's latency) an array policy decides after the tick's
    # step is launched; the outcomes must be those of deciding first
    from pathlib import Path

    from realissim.policy.cfm import load_checkpoint_policy

    ckpt = sorted((Path(__file__).parents[1] / "bench/data/eval-ckpt").glob("ckpt-*.pt"))[-1]
    from realissim.twind.core import make_state

    physics = type(make_state(model, 1).physics)
    steps = []
    orig = physics.step
    monkeypatch.setattr(physics, "step", lambda self, *a, **k: (steps.append(1),
                                                                 orig(self, *a, **k))[1])

    class Spy:
        """The checkpoint's policy, noting how many ticks were stepped when it decides."""

        def __init__(self):
            self.inner = load_checkpoint_policy(ckpt, scene_hash=model.scene.hash,
                                                body_names=model.body_names)
            self.period, self.seen = self.inner.period, []

        def reset(self, nworld, seeds):
            self.inner.reset(nworld, seeds)

        def act_batch(self, obs, pts, active):
            self.seen.append(len(steps))
            return self.inner.act_batch(obs, pts, active)

    eps = episodes_for(STARTS, 1, seed=3)
    out = {}
    for overlap in (False, True):
        steps.clear()
        spy = Spy()
        cfg = EvalConfig(max_sim_s=2.0, latency_s=1.5 * model.dt, overlap=overlap)
        out[overlap] = (evaluate(model, spy, eps, nworld=3, config=cfg), spy.seen)
    (first, seen_first), (during, seen_during) = out[False], out[True]
    assert [o.__dict__ for o in first.outcomes] == [o.__dict__ for o in during.outcomes]
    assert first.world_ticks == during.world_ticks
    assert seen_first[0] == 0 and seen_during[0] == 1  # tick 0: before / after its step
    assert len(seen_first) == len(seen_during) > 2


def test_launching_each_tick_before_its_bookkeeping_changes_no_outcome(kin, monkeypatch):
    # mujoco-warp (warp's CPU device here, CUDA on the GPU machine): the next tick is launched
    # before the host reads the last one's snapshot wherever no decision changes it; every
    # outcome, failure row (stuck and short) and world-tick must equal the serial loop's
    from pathlib import Path

    from realissim.policy.cfm import load_checkpoint_policy
    from realissim.twind.physics import warp_backend

    wmodel = build(SCENE, "mujoco-warp", "cpu")
    ckpt = sorted((Path(__file__).parents[1] / "bench/data/eval-ckpt").glob("ckpt-*.pt"))[-1]
    steps, reads = [], []
    step, state = warp_backend.WarpPhysics.step, warp_backend._CopiedSnapshot.state
    monkeypatch.setattr(warp_backend.WarpPhysics, "step",
                        lambda self, *a: (steps.append(1), step(self, *a))[1])
    monkeypatch.setattr(warp_backend._CopiedSnapshot, "state",
                        lambda self: (reads.append((self._number, len(steps))),
                                      state(self))[1])
    eps = episodes_for(STARTS, 1, seed=5)
    runs = {"pusher": (lambda: Pusher(kin),
                       EvalConfig(max_sim_s=3.0, stuck_s=1.0, save_short=True)),
            # chunks a tick late: decision ticks launch ahead too (the overlap)
            "checkpoint": (lambda: load_checkpoint_policy(ckpt, scene_hash=SCENE.hash,
                                                          body_names=wmodel.body_names),
                           EvalConfig(max_sim_s=2.0, stuck_s=0.5, latency_s=1.5 / 60))}
    for name, (make, cfg) in runs.items():
        out = {}
        for pipe in (False, True):
            steps.clear()
            reads.clear()
            cfg.pipeline = pipe
            res = evaluate(wmodel, make(), eps, nworld=3, config=cfg)
            first = dict(reversed(reads))  # steps launched when each snapshot was first read
            out[pipe] = res, [first[k] for k in sorted(first)]
        (serial, r0), (piped, r1) = out[False], out[True]
        assert [o.__dict__ for o in serial.outcomes] == [o.__dict__ for o in piped.outcomes]
        assert serial.world_ticks == piped.world_ticks
        assert serial.failure_info == piped.failure_info and len(serial.failures) > 0
        assert all(np.array_equal(a, b) for a, b in zip(serial.failures, piped.failures))
        assert r0 == list(range(len(r0)))  # serial: tick t is read before tick t + 1 starts
        ahead = sum(n == t + 1 for t, n in enumerate(r1))
        # pipelined: ahead at every tick but the decisions (Pusher: every 10th, latency 0);
        # with the latency, at every tick
        assert ahead == (len(r1) if name == "checkpoint" else len(r1) - len(r1[::10])), name


class Confident:
    """Holds the arm still but claims progress 1 from its first chunk on (every period)."""

    period = 30

    def reset(self, nworld, seeds):
        pass

    def act(self, states):
        return [None if s is None else
                Chunk(np.column_stack([np.tile(s.q_des, (32, 1)), np.ones(32)]), 1.0, "sure")
                for s in states]


def test_the_stop_waits_for_the_progress_to_hold(model):
    eps = episodes_for(STARTS[:1], 1)
    at_once = evaluate(model, Confident(), eps, 1, EvalConfig(max_sim_s=5.0)).outcomes[0]
    held = evaluate(model, Confident(), eps, 1,
                    EvalConfig(max_sim_s=5.0, stop_hold_s=0.7)).outcomes[0]
    assert at_once.progress_success and held.progress_success
    assert not at_once.success and not held.success  # it never moved the block
    # at once: the first chunk (1 s) runs out, then settles; held 0.7 s: the decision at
    # 0.5 s still went out, so its chunk runs to 1.5 s first
    assert at_once.sim_time == pytest.approx(1.0 + 0.3, abs=0.05)
    assert held.sim_time == pytest.approx(1.5 + 0.3, abs=0.05)


def test_scored_at_the_stop_an_episode_runs_until_the_policy_stops(model):
    goal = SCENE.body("tblock").goal
    at_goal = [(float(goal.pos[0]), float(goal.pos[1]), yaw_from_quat(goal.quat))]
    eps = episodes_for(at_goal, 1)
    early = evaluate(model, Confident(), eps, 1, EvalConfig(max_sim_s=5.0)).outcomes[0]
    late = evaluate(model, Confident(), eps, 1,
                    EvalConfig(max_sim_s=5.0, score_at_stop=True)).outcomes[0]
    # held at the goal: a success after settle_s; scored at the stop, once the chunk ran out
    assert early.success and early.sim_time == pytest.approx(0.3, abs=0.05)
    assert late.success and late.sim_time == pytest.approx(1.0 + 0.3, abs=0.05)
    never = evaluate(model, HoldStill(), eps, 1,
                     EvalConfig(max_sim_s=2.0, score_at_stop=True)).outcomes[0]
    assert never.success and never.sim_time == pytest.approx(2.0, abs=0.05)  # to the end
