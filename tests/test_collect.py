"""Offline demo collection: the expert in N worlds of the batched core, one MCAP per episode,
read back by the project's reader exactly as the daemon's recordings are."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from realissim.clients.train import load_demos
from realissim.policy.starts import random_starts
from realissim.protocol.poses import yaw_from_quat
from realissim.protocol.recording import load_folder
from realissim.twind.collect import collect
from realissim.twind.core import build
from realissim.twind.scene import load_scene

SCENE = load_scene("pusht")
GOAL = np.array([0.55, 0.10, math.radians(45.0)])


@pytest.fixture(scope="module")
def model():
    return build(SCENE)


@pytest.fixture(scope="module")
def tight(model, tmp_path_factory):
    """Four demos from seed 3, ending within half the tolerances, on four worlds."""
    folder = tmp_path_factory.mktemp("tight")
    return folder, collect(model, folder, 4, seed=3, nworld=4, aim=0.4, end_within=0.5,
                           max_sim_s=40.0)


def pose_error(d) -> tuple[float, float]:
    p, yaw = d.body_pos[-1, 0, :2], yaw_from_quat(d.body_quat[-1, 0])
    dy = abs((yaw - GOAL[2] + math.pi) % (2 * math.pi) - math.pi)
    return float(np.linalg.norm(p - GOAL[:2])), math.degrees(dy)


def test_collected_demos_read_back_as_recordings_of_the_twin(tight):
    folder, rep = tight
    assert rep.episodes == 4 and rep.successes == len(rep.kept) >= 3
    recs = sorted(load_folder(folder), key=lambda r: r.path.name)
    assert [r.path.name for r in recs] == sorted(p.name for p in rep.kept)
    starts = random_starts(4, 3, GOAL)
    for rec in recs:
        i = int(rec.path.stem.split("-s")[1]) - 3000  # seed 3: experts 3000 + i
        assert rec.success is True and rec.scene_hash == SCENE.hash
        # every tick's state from t = 0, the block where the seeded start put it
        assert rec.t[0] == 0.0 and np.allclose(np.diff(rec.t), 1 / 60)
        np.testing.assert_allclose(rec.body_pos[0, 0, :2], starts[i, :2], atol=1e-9)
        assert abs(yaw_from_quat(rec.body_quat[0, 0]) - starts[i, 2]) < 1e-6
        assert len(rec.commands) > 10  # the expert's trajectories, as the twin accepted them
    for d in load_demos(folder):
        # within half the tolerances (5 mm / 2.5 deg) where it ended, not 1 cm / 5 deg
        dp, dy = pose_error(d)
        assert dp < 0.005 and dy < 2.5, (d.name, dp, dy)


def test_batching_does_not_change_a_demo(model, tight, tmp_path):
    folder, rep = tight
    one = collect(model, tmp_path, 4, seed=3, nworld=1, aim=0.4, end_within=0.5,
                  max_sim_s=40.0)
    assert [p.name for p in one.kept] == [p.name for p in rep.kept]
    a = {d.name: d for d in load_demos(folder)}
    for d in load_demos(tmp_path):
        for f in ("t", "q", "q_des", "body_pos", "body_quat"):
            np.testing.assert_array_equal(getattr(d, f), getattr(a[d.name], f), err_msg=f)


def test_failed_episodes_are_written_only_when_asked(model, tmp_path):
    # 1.5 s is too short for any push to finish: every episode fails
    rep = collect(model, tmp_path / "none", 2, seed=4, nworld=2, max_sim_s=1.5)
    assert rep.successes == 0 and rep.kept == []
    rep = collect(model, tmp_path / "all", 2, seed=4, nworld=2, max_sim_s=1.5, keep_failed=True)
    recs = load_folder(tmp_path / "all")
    assert len(rep.kept) == len(recs) == 2 and all(r.success is False for r in recs)
    assert load_demos(tmp_path / "all") == []  # realissim-train skips failed demos
    assert all(abs(r.t[-1] - 1.5) < 2 / 60 for r in recs)


def test_cli_collects_and_refuses_bad_arguments(tmp_path):
    cmd = [sys.executable, "-m", "realissim.twind.cli", "collect", "--episodes", "2", "--envs",
           "2", "--seed", "5", "--no-progress", "--record", str(tmp_path / "d")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["episodes"] == 2 and out["recordings"] == len(list((tmp_path / "d").glob("*.mcap")))
    assert out["recordings"] == out["successes"] >= 1
    for bad, says in ((["--aim", "0"], "aim 0.0 must lie in"),
                      (["--end-within", "1.5"], "end_within 1.5 must lie in"),
                      (["--episodes", "0"], "--episodes and --envs must be >= 1")):
        r = subprocess.run(cmd[:-2] + bad + ["--record", str(tmp_path / "x")],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and says in r.stderr, (bad, r.stderr)


def test_demos_from_saved_states_start_exactly_there(model, tmp_path):
    from realissim.twind.core import load_state
    from realissim.twind.evaluate import (
        EvalConfig,
        HoldStill,
        episodes_for,
        evaluate,
        save_failures,
    )

    # states where holding still got stuck: the arm at home, the block at two starts
    res = evaluate(model, HoldStill(), episodes_for([(0.50, 0.05, 0.1), (0.60, -0.08, 2.6)], 1),
                   nworld=2, config=EvalConfig(max_sim_s=1.0, stuck_s=0.5))
    save_failures(model, res, tmp_path / "stuck.npz")
    saved = load_state(model, tmp_path / "stuck.npz")
    rows = saved.physics.get_exact()
    rep = collect(model, tmp_path / "virtual", 2, seed=6, nworld=2, start_states=rows,
                  max_sim_s=40.0)
    assert rep.successes == len(rep.kept) == 2
    recs = sorted(load_folder(tmp_path / "virtual"), key=lambda r: r.path.name)
    obs = saved.observe()
    for k, rec in enumerate(recs):
        assert rec.t[0] == 0.0  # its clock starts at 0; everything else is the saved state's
        np.testing.assert_array_equal(rec.q[0], obs.q[k])
        np.testing.assert_array_equal(rec.body_pos[0], obs.body_pos[k])
        np.testing.assert_array_equal(rec.body_quat[0], obs.body_quat[k])
        assert rec.success is True
