"""realissim-train mixes real and virtual demos: batches draw each set by its weight."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from realissim.policy.cfm import DemoArrays, PolicyConfig, build_dataset, build_mixed_dataset
from realissim.policy.cfm.dataset import batch_indices
from realissim.twind.recording import Recorder
from realissim.twind.scene import load_scene

from .recording_helpers import synth_state

SCENE = load_scene("pusht")
CFG = PolicyConfig(channels=(16, 32), cond_dim=32)


def demo(n: int, k: int) -> DemoArrays:
    """A synthetic demo of ``n`` states (its joints drift; any valid arrays do here)."""
    rng = np.random.default_rng(k)
    t = np.arange(n) / 60.0
    q = SCENE.robot.q_init + np.cumsum(rng.normal(0, 1e-3, (n, 7)), 0)
    pos = np.tile([0.5, 0.0, 0.02], (n, 1, 1))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1, 1))
    return DemoArrays(t, q, q + 1e-3, ("tblock",), pos, quat, scene_hash=SCENE.hash,
                      name=f"d{k}")


def virtual_share(data, draws: int = 100_000, seed: int = 0, nreal: int = 4):
    """The share of virtual pairs in ``draws`` sampled pairs, and the draws per demo."""
    g = torch.Generator().manual_seed(seed)
    n = min(1000, len(data))  # a batch holds at most the whole set
    idx = torch.cat([batch_indices(data, 1000, g) for _ in range(draws // n)]).numpy()
    return float(np.mean(data.demo[idx] >= nreal)), np.bincount(data.demo[idx],
                                                                minlength=len(set(data.demo)))


def test_batches_draw_real_and_virtual_demos_by_their_weights():
    real = [demo(60, k) for k in range(4)]  # 240 pairs
    virtual = [demo(15, 10 + k) for k in range(2)]  # 30 pairs
    for w in (0.5, 0.25, 0.8):
        data = build_mixed_dataset(real, virtual, CFG, w)
        share, per_demo = virtual_share(data)
        assert share == pytest.approx(w, abs=0.01), (w, share)
        assert per_demo.min() > 0  # every demo of both sets is drawn
        # within a set, draws are uniform over its pairs: the two virtual demos equally
        assert per_demo[4] == pytest.approx(per_demo[5], rel=0.1)
    # no weight: one plain set, virtual pairs drawn in proportion (30 of 270)
    plain = build_mixed_dataset(real, virtual, CFG)
    assert plain.weights is None
    assert virtual_share(plain)[0] == pytest.approx(30 / 270, abs=0.01)
    # real demos alone sample exactly as before mixing existed
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    only = build_dataset(real, CFG)
    assert torch.equal(batch_indices(only, 64, g1), torch.randint(len(only), (64,), generator=g2))


@pytest.mark.parametrize("hold", [0.0, 0.15])
def test_a_virtual_demo_from_midway_keeps_the_progress_of_the_state_it_starts_from(hold):
    """The expert's demo from a mined state (here: the tail of a real demo) labels the same
    states with the same progress as the real demo, not from 0 at its start."""
    cfg = PolicyConfig(channels=(16, 32), cond_dim=32, goal_hold=hold,
                       virtual_progress="remaining")
    real = demo(600, 0)  # 10 s
    k = 420
    tail = DemoArrays(real.t[k:] - real.t[k] + 3.0, real.q[k:], real.q_des[k:],
                      real.body_names, real.body_pos[k:], real.body_quat[k:],
                      scene_hash=SCENE.hash, name="virtual")
    data = build_mixed_dataset([real], [tail], cfg)
    prog_real = data.actions[data.demo == 0, :, -1]
    prog_virtual = data.actions[data.demo == 1, :, -1]
    assert len(prog_virtual) == len(prog_real) - k  # the same goal hold in seconds
    assert prog_virtual[0, 0] > 0.6  # 7 of 10 s done; not 0
    np.testing.assert_allclose(prog_virtual, prog_real[k:], atol=1e-9)
    # virtual demos alone have nothing to measure against: from 0, as real ones
    alone = build_mixed_dataset([], [tail], cfg)
    assert alone.actions[0, 0, -1] < 0.02
    # the default labels every demo from 0 at its start
    elapsed = build_mixed_dataset([real], [tail], dataclasses.replace(
        cfg, virtual_progress="elapsed"))
    assert elapsed.actions[elapsed.demo == 1, 0, -1][0] < 0.02
    with pytest.raises(ValueError, match="virtual_progress"):
        PolicyConfig(virtual_progress="later")


def test_bad_weights_are_refused():
    real, virtual = [demo(20, 0)], [demo(20, 1)]
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        build_mixed_dataset(real, virtual, CFG, 1.5)
    with pytest.raises(ValueError, match="both real and virtual"):
        build_mixed_dataset(real, [], CFG, 0.3)


def write_demo(path, n: int, t0: float) -> None:
    rec = Recorder(path, SCENE, {"source": "test"})
    for i in range(n):
        rec.write_state(synth_state(SCENE, i, t0))
    rec.close(success=True)


def test_train_cli_mixes_virtual_demos(tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "virt").mkdir()
    for k in range(2):
        write_demo(tmp_path / "real" / f"r{k}.mcap", 40, 10.0 * k)
    write_demo(tmp_path / "virt" / "v0.mcap", 30, 50.0)
    base = [sys.executable, "-m", "realissim.clients.train", "--demos", str(tmp_path / "real"),
            "--channels", "16,32", "--cond-dim", "32", "--batch", "8", "--steps", "3",
            "--ckpt-every", "3", "--quiet"]
    r = subprocess.run(base + ["--out", str(tmp_path / "run"), "--virtual-demos",
                               str(tmp_path / "virt"), "--virtual-weight", "0.5"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "3 demos (1 virtual), 110 chunks" in r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["step"] == 3
    r = subprocess.run(base + ["--out", str(tmp_path / "run2"), "--virtual-weight", "0.5"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--virtual-weight needs --virtual-demos" in r.stderr


def test_goal_hold_puts_progress_0_9_after_the_goal_is_reached():
    """Each demo gets a hold at its last state: the pair at the state where the demo reached
    its goal is labelled 1 / (1 + hold), and the appended pairs repeat that state, still."""
    d = demo(601, 0)  # 10 s at 60 Hz
    plain = build_dataset([d], CFG)
    held = build_dataset([d], PolicyConfig(channels=(16, 32), cond_dim=32, goal_hold=0.15))
    assert len(plain) == 601 and len(held) == 601 + 90
    # the first waypoint of the chunk at the goal state: (10 s + H/m) of the 11.5 s demo
    first = (10.0 + CFG.horizon / CFG.chunk) / 11.5
    assert held.actions[600, 0, 7] == pytest.approx(first, abs=1e-6)
    assert plain.actions[600, 0, 7] == pytest.approx(1.0)
    assert held.actions[600, 0, 7] < 0.9 < held.actions[600 + 30, 0, 7]
    assert np.array_equal(held.obs[601:], np.repeat(held.obs[600:601], 90, axis=0))
    assert np.allclose(held.actions[601:, :, :7], 0.0)  # q' held: no offsets
    assert np.array_equal(held.obs[:601], plain.obs)
    with pytest.raises(ValueError, match="goal_hold 1.5 must lie in"):
        PolicyConfig(goal_hold=1.5)
