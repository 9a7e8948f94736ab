"""The flow replayed as a CUDA graph samples what the eager loop samples, for any batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from realissim.policy.cfm.config import PolicyConfig
from realissim.policy.cfm.flow import sample
from realissim.policy.cfm.graphed import GraphedSampler, bucket
from realissim.policy.cfm.normalize import Normalizer
from realissim.policy.cfm.policy import Policy, make_net

from .markers import needs_cuda


def test_batches_pad_to_the_next_power_of_two():
    assert [bucket(n) for n in (1, 2, 3, 4, 5, 33, 60, 64, 65)] == [1, 2, 4, 4, 8, 64, 64, 64,
                                                                     128]


def test_the_cpu_policy_samples_eagerly():
    cfg = PolicyConfig(channels=(32, 64), cond_dim=64)
    pol = Policy(cfg, make_net(cfg), Normalizer.fit(np.zeros((4, cfg.obs_dim)) + 1e-3),
                 Normalizer.fit(np.zeros((4, cfg.action_dim)) + 1e-3))
    assert pol._graphed is None
    with pytest.raises(ValueError, match="CUDA"):
        GraphedSampler(pol.net)(torch.zeros(1, cfg.obs_dim), torch.zeros(1, cfg.chunk, 8), 2)


def _net(cfg: PolicyConfig) -> torch.nn.Module:
    torch.manual_seed(0)
    return make_net(cfg).cuda().eval()


@needs_cuda
def test_graph_replay_matches_the_eager_loop_for_every_batch():
    cfg = PolicyConfig(channels=(32, 64), cond_dim=64)
    net = _net(cfg)
    graphed = GraphedSampler(net)
    g = torch.Generator(device="cuda").manual_seed(3)
    shape = (cfg.chunk, cfg.action_dim)
    for n in (1, 3, 5, 60, 3, 1):
        cond = torch.randn((n, cfg.obs_dim), generator=g, device="cuda")
        x0 = torch.randn((n, *shape), generator=g, device="cuda")
        want = sample(net, cond, shape, 4, x0=x0)
        junk = [torch.randn(1 << 16, device="cuda") for _ in range(8)]  # reuse freed memory
        got = graphed(cond, x0, 4)
        del junk
        assert got.shape == (n, *shape)
        assert torch.allclose(got, want, atol=1e-4, rtol=1e-4), (n, (got - want).abs().max())
    # 3 and 5 share no graph; the second 3 and 1 replayed the first ones'
    assert sorted(k[0] for k in graphed.captured) == [1, 4, 8, 64]


@needs_cuda
def test_a_cuda_policy_acts_as_its_eager_twin():
    cfg = PolicyConfig(channels=(32, 64), cond_dim=64)
    net = _net(cfg)
    rng = np.random.default_rng(0)
    norms = (Normalizer.fit(rng.normal(size=(64, cfg.obs_dim))),
             Normalizer.fit(rng.normal(size=(64, cfg.action_dim))))
    fast = Policy(cfg, net, *norms, "cuda")
    slow = Policy(cfg, net, *norms, "cuda", cuda_graphs=False)
    assert fast._graphed is not None and slow._graphed is None
    q = rng.uniform(-0.5, 0.5, (6, 7))
    pos, quat = rng.normal(size=(6, 3)), np.tile([1.0, 0, 0, 0], (6, 1))
    for seed in (0, 1):
        a = fast.act(q, q, pos, quat, seed=seed, steps=5)
        b = slow.act(q, q, pos, quat, seed=seed, steps=5)
        np.testing.assert_allclose(a, b, atol=1e-4)
    noise = rng.normal(size=(6, cfg.chunk, cfg.action_dim))
    np.testing.assert_allclose(fast.sample(q, q, pos, quat, noise=noise),
                               slow.sample(q, q, pos, quat, noise=noise), atol=1e-4)


@needs_cuda
def test_an_image_policy_replays_its_flow_after_an_eager_encoder():
    cfg = PolicyConfig(repr="wrist", channels=(32, 64), cond_dim=64, vision_width=16,
                       image_size=(32, 32))
    net = _net(cfg)
    rng = np.random.default_rng(1)
    norms = (Normalizer.fit(rng.normal(size=(64, 2 * 7))),  # an image policy's low-dim obs
             Normalizer.fit(rng.normal(size=(64, cfg.action_dim))))
    fast = Policy(cfg, net, *norms, "cuda")
    slow = Policy(cfg, net, *norms, "cuda", cuda_graphs=False)
    q = rng.uniform(-0.5, 0.5, (3, 7))
    img = rng.integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    for seed in (0, 1):
        np.testing.assert_allclose(fast.act(q, q, seed=seed, steps=4, image=img),
                                   slow.act(q, q, seed=seed, steps=4, image=img), atol=1e-4)
