"""Training steps replayed as one CUDA graph: they train, checkpoint and resume as eager ones."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from realissim.policy.cfm.checkpoint import load_checkpoint
from realissim.policy.cfm.config import PolicyConfig
from realissim.policy.cfm.dataset import ChunkDataset
from realissim.policy.cfm.policy import make_net
from realissim.policy.cfm.train import lr_at, train
from realissim.policy.cfm.train_step import draw_rows

from .markers import needs_cuda

CFG = PolicyConfig(channels=(16, 32), cond_dim=32, batch=64, lr=3e-3)


def _learnable(n: int = 512, weighted: bool = False) -> ChunkDataset:
    """Chunks that are a fixed function of the observation: the loss can fall far."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, CFG.obs_dim))
    ramp = np.linspace(0, 1, CFG.chunk)[None, :, None]
    act = np.tanh(obs[:, None, :CFG.action_dim]) * ramp
    w = None
    if weighted:
        w = np.where(np.arange(n) % 2 == 0, 3.0, 1.0)
        w /= w.sum()
    return ChunkDataset(obs, act, np.zeros(n, int), "test", weights=w)


def test_rows_are_drawn_by_their_weights_without_a_host_read():
    w = torch.tensor([0.0, 1.0, 0.0, 3.0, 0.0], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    rows = draw_rows(5, 40000, torch.cumsum(w, 0), torch.device("cpu"), g)
    counts = np.bincount(rows.numpy(), minlength=5)
    assert counts[[0, 2, 4]].sum() == 0  # rows of weight 0 never come
    assert counts[3] / counts[1] == pytest.approx(3.0, rel=0.05)
    uniform = draw_rows(5, 1000, None, torch.device("cpu"), g)
    assert set(uniform.tolist()) == {0, 1, 2, 3, 4}


def test_a_graphed_step_is_refused_off_cuda(tmp_path):
    with pytest.raises(ValueError, match="CUDA"):
        train(CFG, _learnable(), tmp_path, 5, 5, "cpu", progress=None, graph=True)


@needs_cuda
@pytest.mark.parametrize("weighted", [False, True])
def test_graphed_training_lowers_the_loss_and_resumes(tmp_path, weighted):
    data = _learnable(weighted=weighted)
    first = train(CFG, data, tmp_path, 300, 150, "cuda", progress=None, graph=True)
    assert first.step == 300 and len(first.losses) == 300
    assert np.mean(first.losses[:20]) > 4 * np.mean(first.losses[-20:])
    blob = load_checkpoint(first.checkpoints[-1])
    # the EMA followed the replayed steps (a graph updating copies would leave it at init)
    moved = [not torch.equal(blob["ema"]["model"][k], blob["model"][k])
             for k in blob["model"]]
    assert any(moved)
    more = train(CFG, data, tmp_path, 400, 150, "cuda", progress=None, graph=True)
    assert more.resumed_from == first.checkpoints[-1] and more.step == 400
    assert len(more.losses) == 100
    assert np.mean(more.losses) < 1.5 * np.mean(first.losses[-100:])
    rows = np.loadtxt(tmp_path / "loss.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(rows[:, 0], np.arange(1, 401))


@needs_cuda
def test_graphed_and_eager_training_reach_the_same_loss_level(tmp_path):
    data = _learnable()
    g = train(CFG, data, tmp_path / "g", 300, 300, "cuda", progress=None, graph=True)
    e = train(CFG, data, tmp_path / "e", 300, 300, "cuda", progress=None, graph=False)
    lg, le = np.mean(g.losses[-50:]), np.mean(e.losses[-50:])
    assert 0.5 < lg / le < 2.0, (lg, le)


def test_the_cosine_schedule_runs_the_rate_down_to_zero():
    cfg = PolicyConfig(lr=2e-3, lr_decay_steps=100)
    assert [lr_at(cfg, s) for s in (0, 50, 100, 500)] == pytest.approx([2e-3, 1e-3, 0, 0])
    assert lr_at(PolicyConfig(lr=2e-3), 10**6) == 2e-3  # 0: constant


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=needs_cuda)])
def test_weights_stop_moving_once_the_rate_has_decayed(tmp_path, device):
    cfg = dataclasses.replace(CFG, lr_decay_steps=10)
    train(cfg, _learnable(), tmp_path, 20, 10, device, progress=None)
    a, b = (load_checkpoint(tmp_path / f"ckpt-{s:07d}.pt")["model"] for s in (10, 20))
    torch.manual_seed(cfg.seed)  # the init train() starts from
    init = make_net(cfg).state_dict()
    assert any(not torch.equal(a[k].cpu(), init[k]) for k in a)  # the first ten moved them
    for k in a:  # the ten after them ran at rate 0
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
