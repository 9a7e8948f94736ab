"""The batched core: exact save/load across processes, forking worlds, step for 1 or N worlds."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from realissim.twind.core import (
    Control,
    StateFileError,
    build,
    fork,
    load_state,
    make_state,
    step,
)
from realissim.twind.scene import load_scene
from realissim.twind.trajectory import TrajectoryBatch, TrajectoryFollower

SCENE = load_scene("pusht")


@pytest.fixture(scope="module")
def model():
    return build(SCENE)


def _push_waypoints(q0: np.ndarray, amp: float = 0.25, m: int = 32) -> np.ndarray:
    q = np.tile(q0, (m, 1))
    q[:, 0] += amp * np.sin(np.linspace(0, np.pi, m))
    q[:, 1] += 0.5 * amp * np.linspace(0, 1, m)
    return np.column_stack([q, np.linspace(0, 1, m)])


def _controls(n_ticks: int, nbody: int, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = np.zeros((n_ticks, 1, nbody, 6))
    w[..., :2] = rng.normal(0.0, 1.5, (n_ticks, 1, nbody, 2))
    w[..., 5] = rng.normal(0.0, 0.05, (n_ticks, 1, nbody))
    return w


def test_saved_state_continues_bit_for_bit_in_another_process(model, tmp_path):
    """A state saved mid-motion, loaded in a fresh process and stepped with the same
    controls, gives the same trajectory, bit for bit, as the original stepping on."""
    st = make_state(model, 1)
    st.start_trajectory(0, _push_waypoints(SCENE.robot.q_init), 1.0, "swing")
    wrenches = _controls(100, model.nbody)
    for k in range(40):  # mid-trajectory, block moving, contacts and warm start in play
        step(model, st, Control(wrench=wrenches[k]))
    path = st.save(tmp_path / "mid.npz")
    np.save(tmp_path / "wrench.npy", wrenches[40:])
    ref = []
    for k in range(40, 100):
        step(model, st, Control(wrench=wrenches[k]))
        ref.append(st.physics.get_exact()[0].copy())
    ref = np.array(ref)
    code = textwrap.dedent(f"""
        import numpy as np
        from realissim.twind.core import Control, build, load_state, step
        from realissim.twind.scene import load_scene
        model = build(load_scene("pusht"))
        st = load_state(model, {str(path)!r})
        out = []
        for w in np.load({str(tmp_path / 'wrench.npy')!r}):
            step(model, st, Control(wrench=w))
            out.append(st.physics.get_exact()[0].copy())
        np.save({str(tmp_path / 'other.npy')!r}, np.array(out))
        print(int(st.seq[0]), st.traj.ids[0])
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [str(int(st.seq[0])), "swing"]
    other = np.load(tmp_path / "other.npy")
    assert other.shape == ref.shape
    assert np.array_equal(other, ref)  # bit for bit, not approximately
    # and the trajectory really moved the arm and the block over those ticks
    assert np.ptp(ref[:, 1]) > 0.05


def test_fork_into_eight_identical_worlds_then_diverge(model):
    online = make_state(model, 1)
    online.start_trajectory(0, _push_waypoints(SCENE.robot.q_init), 1.0)
    for _ in range(20):
        step(model, online)
    worlds = fork(online, 0, 8)
    assert worlds.nworld == 8 and np.all(worlds.seq == online.seq[0])
    assert np.array_equal(worlds.physics.get_exact(), np.tile(online.physics.get_exact(), (8, 1)))
    for _ in range(30):  # identical controls (the same trajectory continues in every world)
        step(model, worlds)
        step(model, online)
    e = worlds.physics.get_exact()
    for k in range(8):
        assert np.array_equal(e[k], e[0]), f"world {k} drifted from world 0"
    assert np.array_equal(e[0], online.physics.get_exact()[0])  # batching changes nothing
    # different controls: a push on the block in world 3 only
    w = np.zeros((8, model.nbody, 6))
    w[3, :, 0] = 3.0
    for _ in range(30):
        step(model, worlds, Control(wrench=w))
    obs = worlds.observe()
    assert np.linalg.norm(obs.body_pos[3, 0] - obs.body_pos[0, 0]) > 5e-3
    assert np.array_equal(obs.body_pos[1], obs.body_pos[0])


def test_q_des_override_and_per_world_trajectories(model):
    st = make_state(model, 3)
    q0 = SCENE.robot.q_init
    st.start_trajectory(1, _push_waypoints(q0), 0.5)
    target = q0 + np.array([0.0, 0.05, 0, 0, 0, 0, 0])
    pts = None
    for _ in range(40):
        pts = step(model, st)
    obs = st.observe()
    assert np.abs(obs.q[0] - q0).max() < 2e-3  # world 0 holds
    assert pts.done[1] and not np.allclose(obs.q[1], q0, atol=1e-2)  # world 1 ran its own
    q_des = np.tile(q0, (3, 1))
    q_des[2] = target
    for _ in range(60):
        step(model, st, Control(q_des=q_des))
    assert np.abs(st.observe().q[2] - target).max() < 5e-3


def test_batched_trajectory_matches_one_world_follower():
    rng = np.random.default_rng(0)
    q0 = np.zeros(7)
    batch = TrajectoryBatch(q0, 4)
    single = [TrajectoryFollower(q0) for _ in range(4)]
    t = 0.0
    for tick in range(200):
        if tick % 17 == 0:
            for w in range(4):
                if rng.random() < 0.6:
                    m = int(rng.integers(1, 40))
                    wp = np.column_stack([rng.normal(0, 0.3, (m, 7)), np.linspace(0, 1, m)])
                    h = float(rng.uniform(0.1, 1.5))
                    batch.start(w, wp, h, t, f"w{w}")
                    single[w].start(wp, h, t, f"w{w}")
        pts = batch.at(np.full(4, t))
        for w in range(4):
            p = single[w].at(t)
            assert np.array_equal(p.q_des, pts.q_des[w])
            assert (p.index, p.progress, p.done) == (pts.index[w], pts.progress[w], pts.done[w])
        t += 1 / 60


def test_load_refuses_another_scene(model, tmp_path):
    st = make_state(model, 2)
    path = st.save(tmp_path / "s.npz")
    other = load_scene("pusht")
    other.source += "\n# another scene\n"
    with pytest.raises(StateFileError, match="scene"):
        load_state(build(other), path)
    (tmp_path / "junk.npz").write_bytes(b"not a state")
    with pytest.raises(StateFileError, match="readable"):
        load_state(model, tmp_path / "junk.npz")
    back = load_state(model, path)
    assert back.nworld == 2 and np.array_equal(back.physics.get_exact(), st.physics.get_exact())


def test_start_many_equals_starting_each_world():
    rng = np.random.default_rng(1)
    a, b = TrajectoryBatch(np.zeros(7), 5), TrajectoryBatch(np.zeros(7), 5)
    wp = np.concatenate([rng.normal(0, 0.2, (3, 40, 7)), np.tile(np.linspace(0, 1, 40),
                                                                (3, 1))[..., None]], axis=2)
    worlds, now = np.array([4, 0, 2]), np.array([0.1, 0.2, 0.3])
    a.start_many(worlds, wp, 0.8, now, "p")
    for k, w in enumerate(worlds):
        b.start(int(w), wp[k], 0.8, float(now[k]), "p")
    for t in np.linspace(0.0, 1.5, 40):
        pa, pb = a.at(np.full(5, t)), b.at(np.full(5, t))
        assert np.array_equal(pa.q_des, pb.q_des) and np.array_equal(pa.done, pb.done)
    assert a.ids == b.ids


def test_asking_twice_at_one_time_changes_nothing_and_commands_are_not_lost():
    # the eval loop asks for the next tick's points while the device steps: a second `at`
    # at the same times must give the same points, and a command in between must count
    rng = np.random.default_rng(2)
    wp = np.concatenate([rng.normal(0, 0.2, (4, 8, 7)), np.tile(np.linspace(0, 1, 8),
                                                               (4, 1))[..., None]], axis=2)
    once, twice = TrajectoryBatch(np.zeros(7), 4), TrajectoryBatch(np.zeros(7), 4)
    for b in (once, twice):
        b.start_many(np.arange(4), wp, 0.5, np.zeros(4), "p")
    for t in np.linspace(0.0, 0.8, 30):  # runs past the horizon: trajectories end
        p1 = once.at(np.full(4, t))
        twice.at(np.full(4, t))
        p2 = twice.at(np.full(4, t))
        assert np.array_equal(p1.q_des, p2.q_des) and np.array_equal(p1.index, p2.index)
        assert np.array_equal(p1.progress, p2.progress) and np.array_equal(p1.done, p2.done)
    twice.at(np.full(4, 1.1))
    twice.start(1, wp[0] + 0.1, 0.5, 1.0)
    after = twice.at(np.full(4, 1.1))  # the new chunk moves world 1: the memo is gone
    assert not np.allclose(after.q_des[1], wp[1, -1, :7]) and not after.done[1]
    twice.hold(np.array([0, 1]), np.full(7, 0.3))
    held = twice.at(np.full(4, 1.1))
    assert np.array_equal(held.q_des[:2], np.full((2, 7), 0.3)) and twice.ids[:2] == ["", ""]
    assert np.array_equal(held.q_des[2:], p1.q_des[2:])


def test_writing_exact_rows_of_many_worlds_at_once_keeps_the_last_row_of_each():
    from realissim.twind.physics.warp_backend import WarpPhysics

    ph = WarpPhysics(SCENE, 4, "cpu", graph=False)
    ph.step(np.tile(SCENE.robot.q_init, (4, 1)) + 0.05)
    rows = ph.get_exact()
    new = rows + np.random.default_rng(0).normal(0, 1e-3, rows.shape)
    ph.set_exact([2, 0, 2], new[[1, 3, 0]])
    got = ph.get_exact()
    f32 = lambda r: np.concatenate([r[:1], r[1:].astype(np.float32).astype(np.float64)])  # noqa: E731
    assert np.array_equal(got[2], f32(new[0])) and np.array_equal(got[0], f32(new[3]))
    assert np.array_equal(got[[1, 3]], rows[[1, 3]])  # untouched worlds keep their state
