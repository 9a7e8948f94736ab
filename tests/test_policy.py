"""The flow-matching policy: trained on real expert recordings, checkpoints, the Zenoh runner."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from realissim.clients.policy_runner import PolicyRunner, RunnerConfig
from realissim.clients.train import load_demos
from realissim.policy.cfm import (
    CheckpointMismatch,
    Policy,
    PolicyConfig,
    build_dataset,
    deploy_copy,
    load_checkpoint,
    train,
)
from realissim.policy.cfm.train import checkpoint_steps, last_checkpoint
from realissim.protocol.limits import DOF, Q_MAX, Q_MIN
from realissim.protocol.messages import BodyPose, Event, ResetRequest, State
from realissim.twind.scene import load_scene, quat_from_yaw
from realissim.twind.twin import Twin

from .conftest import Collector, Daemon
from .policy_demos import record_expert_demos

# block starts near the goal so each expert episode is a few seconds of sim time
STARTS = [(0.50, 0.05, 0.3), (0.58, 0.14, 1.2), (0.52, 0.16, 0.6), (0.60, 0.05, 0.9)]
SMALL = dict(channels=(32, 64), cond_dim=64, batch=64, lr=2e-3)
STEPS, EVERY = 400, 20
# the runner's stop threshold here: 400 steps on 4 demos give a policy whose own progress
# plateaus anywhere in 0.75-0.93 from STARTS[0] depending on the machine (CI's reached 0.748),
# so a threshold near the plateau would test the policy's training, not the runner stopping
STOP = 0.5


@pytest.fixture(scope="module")
def scene():
    return load_scene("pusht.yaml")


@pytest.fixture(scope="module")
def demo_dir(scene, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("demos")
    record_expert_demos(scene, STARTS, d, max_sim_s=6.0)
    return d


@pytest.fixture(scope="module")
def demos(demo_dir):
    return load_demos(demo_dir, include_failed=True)


@pytest.fixture(scope="module")
def run(demos, one_thread, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    cfg = PolicyConfig(**SMALL)
    train(cfg, build_dataset(demos, cfg), out, STEPS, EVERY, progress=None)
    return out


class TipFK:
    """Pusher-tip position from joints, on the twin's own MuJoCo model."""

    def __init__(self, scene):
        twin = Twin(scene, mode="offline")
        self.m, self.idx = twin.model.mjm, twin.model.idx
        self.d = mujoco.MjData(self.m)
        self.local = np.array([0.0, 0.0, scene.robot.tool.tip_offset])

    def __call__(self, q: np.ndarray) -> np.ndarray:
        self.d.qpos[self.idx.arm_qpos] = q
        mujoco.mj_kinematics(self.m, self.d)
        b = self.idx.tool_body
        return self.d.xpos[b] + self.d.xmat[b].reshape(3, 3) @ self.local


def test_demos_become_chunks_that_end_at_progress_one(demos):
    cfg = PolicyConfig(**SMALL)
    data = build_dataset(demos, cfg)
    assert len(data) == sum(len(d.t) for d in demos)
    assert data.actions.shape[1:] == (32, DOF + 1)
    for k, d in enumerate(demos):
        a = data.actions[data.demo == k]
        assert a[0, 0, DOF] == pytest.approx(1 / 32 / (d.t[-1] - d.t[0]), rel=1e-6)
        assert a[-1, :, DOF] == pytest.approx(np.ones(32))  # every demo ends at the goal
        assert np.all(np.diff(a[:, -1, DOF]) >= 0)
        # chunk offsets are relative to the q' in force: adding it back gives q' ahead
        i = len(d.t) // 2
        tk = d.t[i] + 1.0  # the last waypoint, one horizon ahead
        want = np.array([np.interp(tk, d.t, d.q_des[:, j]) for j in range(DOF)])
        np.testing.assert_allclose(a[i, -1, :DOF] + d.q_des[i], want, atol=1e-12)


def test_mixed_scenes_and_bad_demos_are_refused(demos):
    import dataclasses

    other = dataclasses.replace(demos[0], scene_hash="deadbeef")
    with pytest.raises(ValueError, match="different scenes"):
        build_dataset([demos[0], other], PolicyConfig(**SMALL))
    with pytest.raises(ValueError, match="no body 'ball'"):
        build_dataset(demos, PolicyConfig(**SMALL, body="ball"))
    with pytest.raises(ValueError, match="NaN"):
        q = demos[0].q.copy()
        q[3, 2] = np.nan
        dataclasses.replace(demos[0], q=q)


def test_training_lowers_the_loss_5x(run):
    rows = checkpoint_steps(run)
    assert [s for s, _, _ in rows] == list(range(EVERY, STEPS + 1, EVERY))
    first, last = rows[0][1], rows[-1][1]
    assert first / last >= 5.0, f"loss {first:.3f} -> {last:.3f}"
    csv = np.loadtxt(run / "loss.csv", delimiter=",", skiprows=1)
    assert csv.shape == (STEPS, 2) and csv[-1, 0] == STEPS


def test_chunks_are_within_limits_and_start_at_the_current_pose(run, demos, scene):
    policy = Policy.from_checkpoint(last_checkpoint(run))
    fk = TipFK(scene)
    b = demos[0].body_index("tblock")
    for d in demos:
        for i in range(0, len(d.t), 40):
            w = policy.sample(d.q[i], d.q_des[i], d.body_pos[i, b], d.body_quat[i, b], seed=i)
            assert np.all(w[:, :DOF] >= Q_MIN - 1e-3) and np.all(w[:, :DOF] <= Q_MAX + 1e-3)
            # the twin starts a chunk from the q' in force, so that is the pose it must
            # continue (the measured arm lags it by up to ~3 cm in the expert's fast moves)
            err = np.linalg.norm(fk(w[0, :DOF]) - fk(d.q_des[i]))
            assert err < 0.01, f"{d.name} state {i}: first waypoint's tip {err * 100:.2f} cm off"


def test_checkpoint_round_trips_exactly(run, demos, tmp_path):
    ck = last_checkpoint(run)
    a, b = Policy.from_checkpoint(ck), Policy.from_checkpoint(ck)
    d = demos[1]
    obs = (d.q[10:15], d.q_des[10:15], d.body_pos[10:15, 0], d.body_quat[10:15, 0])
    np.testing.assert_array_equal(a.sample(*obs, seed=7), b.sample(*obs, seed=7))
    assert not np.array_equal(a.sample(*obs, seed=7), a.sample(*obs, seed=8))
    blob = load_checkpoint(ck)
    assert blob["step"] == STEPS and blob["scene_hash"] == d.scene_hash
    assert blob["config"] == PolicyConfig(**SMALL)


def test_progress_flows_from_zero_unless_asked(run, demos):
    """Progress's flow start is 0 (calm_progress): a chunk does not depend on the progress
    noise handed in, and for one state progress varies less between draws than when drawn."""
    ck = last_checkpoint(run)
    calm, noisy = Policy.from_checkpoint(ck), Policy.from_checkpoint(ck, progress_noise=True)
    d, k = demos[0], 64
    i = len(d.t) // 2
    obs = [np.repeat(a[None], k, 0) for a in (d.q[i], d.q_des[i], d.body_pos[i, 0],
                                              d.body_quat[i, 0])]
    rng = np.random.default_rng(0)
    noise = rng.standard_normal((k, calm.cfg.chunk, calm.cfg.action_dim))
    other = noise.copy()
    other[..., DOF] = rng.standard_normal(other.shape[:-1])
    kept = noise.copy()
    a = calm.sample(*obs, noise=noise)
    np.testing.assert_array_equal(noise, kept)  # the caller's noise is not zeroed in place
    np.testing.assert_array_equal(a, calm.sample(*obs, noise=other))
    b = noisy.sample(*obs, noise=noise)
    assert not np.allclose(b, noisy.sample(*obs, noise=other))
    spread_calm, spread_noisy = a[..., DOF].std(0).mean(), b[..., DOF].std(0).mean()
    # 0.35x on the development CPU; the tiny net differs a little between machines
    assert spread_calm < 0.7 * spread_noisy, (spread_calm, spread_noisy)


def test_resume_continues_exactly(demos, one_thread, tmp_path):
    cfg = PolicyConfig(**SMALL)
    data = build_dataset(demos, cfg)
    train(cfg, data, tmp_path / "a", 30, 10, progress=None)
    train(cfg, data, tmp_path / "b", 25, 10, progress=None)
    # as after a crash: the last 5 steps logged, their checkpoint never written
    (tmp_path / "b" / "ckpt-0000025.pt").unlink()
    res = train(cfg, data, tmp_path / "b", 30, 10, progress=None)
    assert res.resumed_from == tmp_path / "b" / "ckpt-0000020.pt" and res.step == 30
    ka = load_checkpoint(tmp_path / "a" / "ckpt-0000030.pt")
    kb = load_checkpoint(tmp_path / "b" / "ckpt-0000030.pt")
    for name in ("model", "ema"):
        sa = ka[name] if name == "model" else ka[name]["model"]
        sb = kb[name] if name == "model" else kb[name]["model"]
        for k in sa:
            assert torch.equal(sa[k], sb[k]), f"{name}.{k} differs after resuming"
    log_a = np.loadtxt(tmp_path / "a" / "loss.csv", delimiter=",", skiprows=1)
    log_b = np.loadtxt(tmp_path / "b" / "loss.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(log_b[:, 0], np.arange(1, 31))  # steps 21-25 not twice
    np.testing.assert_array_equal(log_a, log_b)


def test_a_deploy_copy_resumes_with_a_fresh_optimiser(demos, one_thread, tmp_path):
    """A checkpoint stripped to its EMA weights (no optimiser state) continues training."""
    cfg = PolicyConfig(**SMALL)
    data = build_dataset(demos, cfg)
    train(cfg, data, tmp_path / "a", 10, 10, progress=None)
    deploy_copy(tmp_path / "a" / "ckpt-0000010.pt", tmp_path / "b" / "ckpt-0000010.pt")
    blob = load_checkpoint(tmp_path / "b" / "ckpt-0000010.pt")
    assert not blob["optimizer"]
    res = train(cfg, data, tmp_path / "b", 15, 5, progress=None)
    assert res.resumed_from == tmp_path / "b" / "ckpt-0000010.pt" and res.step == 15
    kb = load_checkpoint(tmp_path / "b" / "ckpt-0000015.pt")
    assert kb["optimizer"]["state"]  # a new optimiser, saved with the new checkpoint
    moved = [k for k in kb["model"] if not torch.equal(kb["model"][k], blob["model"][k])]
    assert moved, "the weights did not train on from the deploy copy"


def test_mismatched_checkpoints_are_refused(run, demos, one_thread, tmp_path):
    ck = last_checkpoint(run)
    with pytest.raises(CheckpointMismatch, match="representation 'state', not 'static'"):
        Policy.from_checkpoint(ck, repr="static")
    with pytest.raises(CheckpointMismatch, match="scene"):
        Policy.from_checkpoint(ck, scene_hash="0123456789abcdef")
    with pytest.raises(CheckpointMismatch, match="chunk"):
        load_checkpoint(ck, config=PolicyConfig(**{**SMALL, "chunk": 16}))
    # resuming a run with another network shape is refused, and the run is left alone
    before = sorted(p.name for p in run.glob("*.pt"))
    cfg = PolicyConfig(**{**SMALL, "channels": (16, 32)})
    with pytest.raises(CheckpointMismatch, match="channels"):
        train(cfg, build_dataset(demos, cfg), run, STEPS + 20, EVERY, progress=None)
    assert sorted(p.name for p in run.glob("*.pt")) == before
    bad = tmp_path / "ckpt-0000001.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointMismatch, match="not a readable checkpoint"):
        load_checkpoint(bad)


def test_train_cli_refuses_another_shape(run, demo_dir):
    cmd = [sys.executable, "-m", "realissim.clients.train", "--demos", str(demo_dir),
           "--out", str(run), "--steps", str(STEPS + 1), "--channels", "16,32", "--quiet",
           "--threads", "1", "--include-failed"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 3, p.stderr
    assert "cannot resume" in p.stderr and "channels" in p.stderr


def test_runner_drives_the_twin_without_gaps_and_stops_on_progress(run, scene, one_thread):
    policy = Policy.from_checkpoint(last_checkpoint(run))
    d = Daemon("--mode", "offline")
    s = d.client()
    states = None
    try:
        d.wait_ready(s)
        states = Collector(s, d.keys.state, State.decode)
        x, y, yaw = STARTS[0]
        z0 = float(scene.body("tblock").init.pos[2])
        reset = ResetRequest(bodies={"tblock": BodyPose(np.array([x, y, z0]), quat_from_yaw(yaw))},
                             q=scene.robot.q_init.copy())
        for r in s.get(d.keys.ctl_reset, payload=reset.encode(), timeout=5.0):
            assert r.ok is not None
        runner = PolicyRunner(s, d.keys, policy, RunnerConfig(period_s=0.5, stop_progress=STOP,
                                                                max_s=30.0))
        done = threading.Thread(target=runner.run)
        done.start()
        done.join(120)
        assert not done.is_alive(), "the runner did not stop"
        res = runner.result
        # the runner's subscriber and ours get each state separately: wait until ours has
        # the one the runner stopped on, or the checks below race the last delivery
        ids = {t.id for t in res.sent}
        if res.reason == "progress":
            states.wait_for(lambda m: m.traj_id in ids
                            and abs(m.traj_progress - res.progress) < 1e-12, timeout=5.0)
        seen = states.snapshot()
    finally:
        if states is not None:
            states.close()
        s.close()
        assert d.stop() == 0, d.output()[-3000:]
    assert res.reason == "progress", (res.reason, res.progress)
    assert res.progress > STOP and res.chunks >= 3
    # the progress it stopped on is one that a state of its chunks reported
    ours_p = np.array([m.traj_progress for m in seen if m.traj_id in {t.id for t in res.sent}])
    assert np.min(np.abs(ours_p - res.progress)) < 1e-12
    sent = {t.id: t for t in res.sent}
    ours = [m for m in seen if m.traj_id in sent]
    assert ours, "the twin never ran one of the runner's chunks"
    seqs = [m.seq for m in seen]
    assert seqs == sorted(seqs)
    # from the first chunk on, every tick runs a chunk of ours that is not yet finished
    # (the first tick of a new chunk holds the previous q': at most one such tick)
    start = next(i for i, m in enumerate(seen) if m.traj_id in sent)
    idle = 0
    for m in seen[start:]:
        if m.traj_id not in sent or m.traj_done:
            idle += 1
            assert idle <= 1, f"tick {m.seq}: the robot waited for a chunk"
        else:
            idle = 0
    # q' follows the chunk: between the waypoints around the one being approached
    for m in ours:
        w = sent[m.traj_id].waypoints[:, :DOF]
        k = m.traj_index
        lo = w[max(k - 1, 0):k + 1].min(0) if k > 0 else None
        if lo is None:
            continue
        hi = w[k - 1:k + 1].max(0)
        assert np.all(m.q_des >= lo - 1e-6) and np.all(m.q_des <= hi + 1e-6), m.seq
    assert np.linalg.norm(ours[-1].q - scene.robot.q_init) > 0.05  # the arm moved


def test_the_runner_stops_only_once_the_progress_held(run):
    from types import SimpleNamespace

    from realissim.protocol.keys import Keys
    from realissim.protocol.messages import BodyState

    policy = Policy.from_checkpoint(last_checkpoint(run))
    runner = PolicyRunner(None, Keys("t"), policy,
                          RunnerConfig(stop_progress=0.5, stop_hold_s=0.2))
    runner._sent_ids = {"ours"}
    q = np.zeros(DOF)
    bodies = BodyState(["tblock"], np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]),
                       np.zeros((1, 3)), np.zeros((1, 3)))

    def feed(runner, seq, t, progress, traj="ours"):
        enc = State(seq, t, 0.0, "online", q, q, q, bodies, traj_id=traj, traj_index=3,
                    traj_progress=progress, traj_done=False).encode()
        runner._on_state(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: enc)))
        return runner._held

    # above, dips below (the hold starts over), above again: held only 0.2 s after 0.3 s
    assert [feed(runner, k, 0.1 * k, p) for k, p in enumerate([0.6, 0.4, 0.6, 0.6, 0.6])] \
        == [False, False, False, False, True]
    assert runner._peak == 0.6
    # no hold: the first state of ours above stops it, another runner's chunk never does
    at_once = PolicyRunner(None, Keys("t"), policy, RunnerConfig(stop_progress=0.5))
    at_once._sent_ids = {"ours"}
    assert not feed(at_once, 0, 0.0, 0.9, traj="theirs") and feed(at_once, 1, 0.1, 0.6)
    with pytest.raises(ValueError, match="stop hold -1"):
        RunnerConfig(stop_hold_s=-1)


def test_policy_package_imports_only_the_protocol():
    """policy/ imports realissim.protocol, itself, numpy, torch, the Panda model and the stdlib."""
    import ast

    root = Path(__file__).resolve().parents[1] / "policy"
    allowed_first_party = ("realissim.protocol", "realissim.policy")
    # matplotlib: the optional loss plot; pinocchio, pink, example_robot_data: kinematics and IK
    allowed_third_party = {"numpy", "torch", "matplotlib", "pinocchio", "pink",
                           "example_robot_data"}
    bad = []
    for f in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            for n in names:
                top = n.split(".")[0]
                if n.startswith("realissim"):
                    ok = n.startswith(allowed_first_party)
                else:
                    ok = top in allowed_third_party or top in sys.stdlib_module_names
                if not ok:
                    bad.append(f"{f.relative_to(root.parent)}:{node.lineno} imports {n}")
    assert not bad, "\n".join(bad)
    assert list(root.rglob("*.py")), "the check found no files"


def _start_cli_runner(d: Daemon, ckpt: Path, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "realissim.clients.policy_runner", "--connect", d.endpoint,
           "--twin", d.twin, "--checkpoint", str(ckpt), "--stop-progress", "1.0", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_runner_cli_stops_on_sigint_and_when_the_twin_goes_away(run):
    import signal

    ckpt = last_checkpoint(run)
    d = Daemon("--mode", "offline")
    s = d.client()
    try:
        d.wait_ready(s)
        # Ctrl-C, and SIGTERM from a launcher (twind demo) or a service manager
        seen = {""}
        for sig in (signal.SIGINT, signal.SIGTERM):
            states = Collector(s, d.keys.state, State.decode)
            p = _start_cli_runner(d, ckpt)
            try:  # this runner's first chunk (the last one's may still be in force)
                m = states.wait_for(lambda m: m.traj_id.startswith("cfm-")
                                    and m.traj_id.rsplit("-", 1)[0] not in seen, 60)
                seen.add(m.traj_id.rsplit("-", 1)[0])  # cfm-<runner>-<chunk>
            finally:
                p.send_signal(sig)
                out = p.communicate(timeout=30)[0]
            states.close()
            assert p.returncode == 0, out
            assert "stopped" in out and "chunks" in out
        # a second runner: the twin goes away under it (once it reported its first chunk)
        events = Collector(s, d.keys.events, Event.decode)
        p = _start_cli_runner(d, ckpt, "--twin-timeout", "2")
        ev = events.wait_for(lambda e: e.source == "policy" and e.reason.startswith("chunk"), 60)
        assert ev.detail["state_seq"] >= 0 and ev.detail["latency_ms"] > 0
        events.close()
    finally:
        s.close()
        assert d.stop() == 0, d.output()[-3000:]
    out = p.communicate(timeout=60)[0]
    assert p.returncode == 1 and "twin gone" in out, out


def test_runner_cli_refuses_a_checkpoint_of_another_scene(run, tmp_path):
    blob = torch.load(last_checkpoint(run), weights_only=True)
    blob["scene_hash"] = "0000000000000000"
    other = tmp_path / "other.pt"
    torch.save(blob, other)
    d = Daemon("--mode", "offline")
    s = d.client()
    try:
        d.wait_ready(s)
        p = _start_cli_runner(d, other)
        out = p.communicate(timeout=60)[0]
    finally:
        s.close()
        assert d.stop() == 0, d.output()[-3000:]
    assert p.returncode == 3 and "was trained on scene 0000000000000000" in out, out
