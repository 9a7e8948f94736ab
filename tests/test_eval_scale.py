"""Evaluation at scale: sweeps sharing worlds equal one run per policy, checkpoints as
batched policies are batch-invariant, and a Ray cluster gives the local run's outcomes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from realissim.policy.cfm import PolicyConfig, load_checkpoint_policy, save_checkpoint
from realissim.policy.cfm.normalize import Normalizer
from realissim.policy.cfm.policy import make_net
from realissim.policy.kinematics import PandaKinematics
from realissim.protocol.limits import DOF
from realissim.twind.core import build
from realissim.twind.eval_cli import load_starts
from realissim.twind.evaluate import EvalConfig, HoldStill, episodes_for, evaluate, evaluate_sweep
from realissim.twind.scene import load_scene

from .test_evaluate import STARTS, Pusher

SCENE = load_scene("pusht")
SMALL = {"channels": (16, 32), "cond_dim": 32, "flow_steps": 3}


@pytest.fixture(scope="module")
def model():
    return build(SCENE)


def make_checkpoint(path, seed: int, step: int):
    """A small untrained checkpoint: its chunks are arbitrary but a pure function of the
    weights, the observation and the noise (what batching and Ray must not change)."""
    cfg = PolicyConfig(**SMALL, seed=seed)
    torch.manual_seed(seed)
    net = make_net(cfg)
    obs = Normalizer(np.zeros(cfg.obs_dim), np.ones(cfg.obs_dim))
    # small offsets around the q' in force so the arm moves but stays near the table
    act = Normalizer(np.zeros((cfg.chunk, cfg.action_dim)),
                     np.full((cfg.chunk, cfg.action_dim), 0.05))
    sd = net.state_dict()
    return save_checkpoint(path, config=cfg, model=sd, ema={"model": sd}, optimizer=None,
                           normalizer={"obs": obs.to_dict(), "act": act.to_dict()},
                           step=step, loss=0.0, scene_hash=SCENE.hash)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    return [make_checkpoint(d / f"ckpt-{s:07d}.pt", seed=s, step=s) for s in (100, 200)]


CFG = EvalConfig(max_sim_s=2.0, stuck_s=1.0)


def test_a_sweep_sharing_worlds_equals_one_run_per_policy(model):
    kin = PandaKinematics.from_scene(SCENE)
    eps = episodes_for(STARTS, 1, seed=3)
    cfg = EvalConfig(max_sim_s=4.5, stuck_s=2.0)
    # 3 + 3 pairs on 4 worlds: the first batch holds both policies
    shared = evaluate_sweep(model, [Pusher(kin), HoldStill()], eps, nworld=4, config=cfg)
    alone = [evaluate(model, Pusher(kin), eps, nworld=3, config=cfg),
             evaluate(model, HoldStill(), eps, nworld=1, config=cfg)]
    for s, a in zip(shared, alone):
        assert [o.__dict__ for o in s.outcomes] == [o.__dict__ for o in a.outcomes]
        assert s.world_ticks == a.world_ticks
        assert all(np.array_equal(x, y) for x, y in zip(s.failures, a.failures))
    # the pushes moved the blocks, holding did not: the two policies really differed
    assert [o.pos_err for o in shared[0].outcomes] != [o.pos_err for o in shared[1].outcomes]


def test_checkpoint_policy_outcomes_do_not_depend_on_batching(model, ckpts):
    torch.set_num_threads(1)
    eps = episodes_for(STARTS, 2, seed=11)
    pols = [load_checkpoint_policy(c, scene_hash=SCENE.hash, body_names=model.body_names,
                                   tick_dt=model.dt) for c in ckpts]
    assert [p.step for p in pols] == [100, 200] and pols[0].period == 30
    one = evaluate(model, pols[0], eps, nworld=1, config=CFG)
    many = evaluate_sweep(model, pols, eps, nworld=8, config=CFG)
    # each world's noise and the physics are batch-invariant; torch's float32 kernels are not
    # quite (other batch shapes, other summation orders: ~1e-8), so continuous results agree to
    # well below the tolerances and every discrete outcome exactly
    discrete = ("start", "repeat", "seed", "success", "progress_success", "sim_time", "stuck")
    for a, b in zip(one.outcomes, many[0].outcomes):
        assert all(getattr(a, k) == getattr(b, k) for k in discrete), (a, b)
        assert a.pos_err == pytest.approx(b.pos_err, abs=1e-6)
        assert a.max_progress == pytest.approx(b.max_progress, abs=1e-5)
    assert max(o.max_progress for o in one.outcomes) > 0  # the network's chunks were followed
    moved = [abs(o.pos_err - np.linalg.norm(np.array(STARTS[o.start][:2]) - [0.55, 0.10]))
             for o in one.outcomes]
    assert max(moved) < 0.5  # sane episodes (nothing exploded)


def test_a_checkpoint_of_another_scene_is_refused(model, ckpts):
    with pytest.raises(ValueError, match="scene"):
        load_checkpoint_policy(ckpts[0], scene_hash="not-this-scene")


def test_eval_ray_without_ray_says_how_to_install(tmp_path):
    code = ("import runpy, sys; sys.modules['ray'] = None; sys.argv[0] = 'twind'; "
            "runpy.run_module('realissim.twind.cli', run_name='__main__')")
    r = subprocess.run([sys.executable, "-c", code, "eval", "--ray", "--policy", "hold",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "pip install ray" in r.stderr, r.stderr


def test_ray_cluster_gives_the_local_outcomes(model, ckpts, tmp_path):
    """`twind eval --ray` on a local 2-CPU cluster (loopback only) reproduces a local run
    episode for episode, and its report has the local one's form."""
    import ray  # noqa: F401  (CI installs the [ray] extra: a missing Ray fails here)
    starts = tmp_path / "three.starts"
    starts.write_text("starts:\n" + "".join(f"  - [{x}, {y}, {float(np.degrees(a))!r}]\n"
                                              for x, y, a in STARTS))
    eps = episodes_for(load_starts(str(starts)), 1, seed=0)
    pols = [load_checkpoint_policy(c, scene_hash=SCENE.hash, body_names=model.body_names,
                                   tick_dt=model.dt) for c in ckpts]
    # Ray runs a num_cpus=1 task with one intra-op thread; torch's float32 sums depend on
    # the thread count, so the local run uses one too
    torch.set_num_threads(1)
    local = evaluate_sweep(model, pols, eps, nworld=3, config=EvalConfig(max_sim_s=2.0))
    code = ("import ray, runpy, sys; ray.init(num_cpus=2, include_dashboard=False, "
            "log_to_driver=False); sys.argv[0] = 'twind'; "
            "print('ray nodes', [n['NodeManagerAddress'] for n in ray.nodes()], "
            "file=sys.stderr); runpy.run_module('realissim.twind.cli', run_name='__main__')")
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # loopback only
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code, "eval", "--ray", "--policy", str(ckpts[0]),
                        "--policy", str(ckpts[1]), "--starts", str(starts), "--repeats", "1",
                        "--envs", "3", "--max-sim-s", "2.0", "--out",
                        str(tmp_path / "out"), "--no-progress"],
                       capture_output=True, text=True, timeout=600, env=env)
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    assert "ray nodes ['127.0.0.1']" in r.stderr and "ray: 2 workers (CPU)" in r.stderr
    doc = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [p["step"] for p in doc["policies"]] == [100, 200]
    assert (tmp_path / "out" / "report.png").stat().st_size > 1000
    for p, lo in zip(doc["policies"], local):
        got = [{k: v for k, v in o.items()} for o in p["outcomes"]]
        assert got == [o.__dict__ for o in lo.outcomes]
    print(f"twind eval --ray (2 checkpoints x 3 episodes): {wall:.1f} s wall", file=sys.stderr)


def test_cli_sweep_report_holds_one_point_per_checkpoint(ckpts, tmp_path):
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "eval", "--policy",
                        str(ckpts[0]), "--policy", str(ckpts[1]), "--repeats", "1",
                        "--envs", "8", "--max-sim-s", "0.5", "--out", str(tmp_path),
                        "--no-progress"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "report.json").read_text())
    assert [p["step"] for p in doc["policies"]] == [100, 200]
    assert all(p["summary"]["episodes"] == 20 for p in doc["policies"])


def test_ray_work_is_split_one_part_per_gpu_in_order():
    from realissim.twind.eval_ray import split, workers

    specs = [f"c{i}" for i in range(5)]
    assert split(specs, 2) == [["c0", "c1", "c2"], ["c3", "c4"]]
    assert split(specs, 8) == [[s] for s in specs]  # never an empty part
    assert sum(split(specs * 4, 8), []) == specs * 4
    assert workers({"GPU": 4.0, "CPU": 64.0}) == (4, True)
    assert workers({"CPU": 2.0}) == (2, False)


def test_eval_takes_the_runners_period_and_flow_steps(model, ckpts):
    from realissim.twind.eval_cli import make_policy

    pol, step = make_policy(str(ckpts[0]), model, "cpu", period_s=0.25, flow_steps=3)
    assert step == 100 and pol.period == round(0.25 / model.dt) and pol.steps == 3
    pol, _ = make_policy(str(ckpts[0]), model, "cpu")
    assert pol.period == round(0.5 / model.dt) and pol.steps is None
    # progress's flow start is 0 unless asked (calm_progress), in every world's draw
    pol.reset(3, [0, 1, 2])
    calm = pol.noise(np.arange(3))
    assert np.all(calm[..., DOF] == 0) and np.all(calm[..., :DOF] != 0)
    noisy, _ = make_policy(str(ckpts[0]), model, "cpu", progress_noise=True)
    noisy.reset(3, [0, 1, 2])
    drawn = noisy.noise(np.arange(3))
    assert np.all(drawn[..., DOF] != 0)
    np.testing.assert_array_equal(drawn[..., :DOF], calm[..., :DOF])
    for bad, why in ((["--period", "1.5"], "must lie in (0, horizon"),
                     (["--period", "0"], "--period must be > 0"),
                     (["--flow-steps", "0"], "--flow-steps >= 1")):
        r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "eval", "--policy",
                            str(ckpts[0]), *bad], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and why in r.stderr, r.stderr


def test_same_shape_checkpoints_are_asked_in_one_stacked_call(model, ckpts, tmp_path,
                                                              monkeypatch):
    """A sweep's same-shape checkpoints answer in one vmapped call: each world's chunk is
    the one its own checkpoint samples alone, also for ragged groups and idle worlds."""
    from dataclasses import replace

    from realissim.policy.cfm import CFMBatchPolicy
    from realissim.twind.core import make_state

    torch.set_num_threads(1)
    third = make_checkpoint(tmp_path / "ckpt-0000300.pt", seed=300, step=300)
    load = [lambda c=c: load_checkpoint_policy(c, scene_hash=SCENE.hash,
                                               body_names=model.body_names, tick_dt=model.dt)
            for c in (*ckpts, third)]
    pols, alone = [f() for f in load], [f() for f in load]
    stack = CFMBatchPolicy.stacked(pols)
    assert stack is not None
    n = 9
    st = make_state(model, n)
    rng = np.random.default_rng(0)
    obs = st.observe()
    obs = replace(obs, q=obs.q + rng.normal(0, 0.05, obs.q.shape),
                  body_pos=obs.body_pos + rng.normal(0, 0.05, obs.body_pos.shape))
    pts = st.traj.at(st.times())
    # member 2 holds worlds 0-1, member 0 worlds 2-6 (two idle), member 1 worlds 7-8 (idle)
    groups = [(2, slice(0, 2)), (0, slice(2, 7)), (1, slice(7, 9))]
    asking = np.array([1, 1, 1, 0, 1, 0, 1, 0, 0], bool)
    for p, sl in groups:
        n_g, seeds = sl.stop - sl.start, list(range(sl.start, sl.stop))
        pols[p].reset(n_g, seeds)
        alone[p].reset(n_g, seeds)
    got = stack.act_groups(obs, pts, asking, groups)
    for (p, sl), (worlds, waypoints, horizon) in zip(groups, got):
        cut = type(obs)(**{k: v[sl] for k, v in obs.__dict__.items()})
        cut_pts = type(pts)(**{k: v[sl] for k, v in pts.__dict__.items()})
        w, ref, h = alone[p].act_batch(cut, cut_pts, asking[sl])
        assert list(worlds) == list(w + sl.start) and horizon == h
        np.testing.assert_allclose(waypoints, ref, atol=1e-5)
    assert len(got[2][0]) == 0  # an idle group gets no chunk
    assert not np.allclose(got[0][1][0], got[1][1][0], atol=1e-3)  # members differ
    # checkpoints of another shape do not stack
    other = tmp_path / "wide"
    other.mkdir()
    cfg = PolicyConfig(channels=(16, 48), cond_dim=32, flow_steps=3)
    net = make_net(cfg)
    sd = net.state_dict()
    norm = {"obs": Normalizer(np.zeros(cfg.obs_dim), np.ones(cfg.obs_dim)).to_dict(),
            "act": Normalizer(np.zeros(cfg.action_dim), np.ones(cfg.action_dim)).to_dict()}
    wide = save_checkpoint(other / "ckpt.pt", config=cfg, model=sd, ema={"model": sd},
                           optimizer=None, normalizer=norm, step=1, loss=0.0,
                           scene_hash=SCENE.hash)
    mixed = [pols[0], load_checkpoint_policy(wide, scene_hash=SCENE.hash,
                                             body_names=model.body_names, tick_dt=model.dt)]
    assert CFMBatchPolicy.stacked(mixed) is None
    # a sweep uses the stack: with the members' own calls broken it still runs
    eps = episodes_for(STARTS, 1, seed=5)
    ref = evaluate_sweep(model, [f() for f in load[:2]], eps, nworld=6, config=CFG, stack=False)

    def broken(*a, **k):
        raise AssertionError("a member was asked alone")

    monkeypatch.setattr(CFMBatchPolicy, "act_batch", broken)
    res = evaluate_sweep(model, [f() for f in load[:2]], eps, nworld=6, config=CFG)
    for a, b in zip(ref, res):
        assert [o.success for o in a.outcomes] == [o.success for o in b.outcomes]
        np.testing.assert_allclose([o.pos_err for o in a.outcomes],
                                   [o.pos_err for o in b.outcomes], atol=1e-6)
    with pytest.raises(AssertionError, match="asked alone"):
        evaluate_sweep(model, [f() for f in load[:2]], eps, nworld=6, config=CFG, stack=False)


def test_stacked_image_checkpoints_sample_what_each_samples_alone(model, tmp_path):
    """The stack also runs the image encoder (ResNet with GroupNorm, spatial softmax) per
    member, and takes normalisers per feature as well as per waypoint."""
    from realissim.policy.cfm import CFMBatchPolicy
    from realissim.twind.core import make_state

    torch.set_num_threads(1)
    cfg = PolicyConfig(repr="wrist", channels=(16, 32), cond_dim=32, flow_steps=2,
                       image_size=(32, 32), vision_width=16, vision_dim=8)
    paths = []
    for s in (1, 2):
        torch.manual_seed(s)
        sd = make_net(cfg).state_dict()
        norm = {"obs": Normalizer(np.zeros(cfg.lowdim), np.ones(cfg.lowdim)).to_dict(),
                "act": Normalizer(np.zeros(cfg.action_dim), np.full(cfg.action_dim, 0.05))
                .to_dict()}
        paths.append(save_checkpoint(tmp_path / f"ckpt-{s:07d}.pt", config=cfg, model=sd,
                                     ema={"model": sd}, optimizer=None, normalizer=norm,
                                     step=s, loss=0.0, scene_hash=SCENE.hash))

    def load(p):
        return load_checkpoint_policy(p, scene_hash=SCENE.hash, body_names=model.body_names,
                                      tick_dt=model.dt)

    pols, alone = [load(p) for p in paths], [load(p) for p in paths]
    stack = CFMBatchPolicy.stacked(pols)
    assert stack is not None
    n = 6
    st = make_state(model, n)
    obs, pts = st.observe(), st.traj.at(st.times())
    images = np.random.default_rng(0).integers(0, 255, (n, 48, 64, 3), dtype=np.uint8)
    groups, asking = [(0, slice(0, 3)), (1, slice(3, 6))], np.ones(n, bool)
    for p, sl in groups:
        for pol in (pols[p], alone[p]):
            pol.reset(3, list(range(sl.start, sl.stop)))
    got = stack.act_groups(obs, pts, asking, groups, images)
    for (p, sl), (_, waypoints, _) in zip(groups, got):
        cut = type(obs)(**{k: v[sl] for k, v in obs.__dict__.items()})
        cut_pts = type(pts)(**{k: v[sl] for k, v in pts.__dict__.items()})
        _, ref, _ = alone[p].act_batch(cut, cut_pts, asking[sl], images=images[sl])
        np.testing.assert_allclose(waypoints, ref, atol=1e-5)
    with pytest.raises(ValueError, match="needs 'wrist' images"):
        stack.act_groups(obs, pts, asking, groups)
