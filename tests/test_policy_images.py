"""Image representations of the flow-matching policy: static, wrist (the twin's renders of
recorded states) and real (recorded camera frames), trained, checkpointed, run and evaluated."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from realissim.clients.policy_runner import PolicyRunner, RunnerConfig, camera_problem
from realissim.clients.train import load_demos, rendered_images, with_images
from realissim.clients.train import main as train_main
from realissim.policy.cfm import (
    CheckpointMismatch,
    Policy,
    PolicyConfig,
    build_dataset,
    load_checkpoint,
    load_checkpoint_policy,
    train,
)
from realissim.policy.cfm.images import load_cache, resize
from realissim.policy.cfm.train import last_checkpoint
from realissim.policy.cfm.vision import ImageEncoder, ResNet18
from realissim.protocol.messages import BodyPose, CameraFrame, ResetRequest, State
from realissim.twind.batch_views import BatchCameraRenderer, find_camera
from realissim.twind.core import build, make_state
from realissim.twind.evaluate import EvalConfig, episodes_for, evaluate
from realissim.twind.scene import load_scene, quat_from_yaw
from realissim.twind.views import SceneRenderer

from .conftest import Collector, Daemon
from .policy_demos import record_expert_demos

STARTS = [(0.50, 0.05, 0.3), (0.58, 0.14, 1.2)]
SIZE = (64, 64)
TINY = dict(channels=(32, 64), cond_dim=64, batch=16, lr=1e-3, vision_width=16,
            image_size=SIZE)
STEPS, EVERY = 40, 20
FRAME = (48, 64)  # the stand-in real camera's (h, w)


def fake_real_frame(st: State) -> np.ndarray:
    """A cheap stand-in for a real camera image: the block and the pusher tip drawn top-down."""
    h, w = FRAME
    img = np.full((h, w, 3), 200, np.uint8)
    vv, uu = np.mgrid[0:h, 0:w]
    b = st.bodies.names.index("tblock")
    marks = ((st.bodies.pos[b, :2], 6, (220, 40, 40)), (st.ee_pos[:2], 3, (40, 40, 220)))
    for (x, y), r, c in marks:
        u, v = (y + 0.25) / 0.5 * w, (x - 0.3) / 0.5 * h
        img[(uu - u) ** 2 + (vv - v) ** 2 <= r * r] = c
    return img


def add_front_frames(rec, st: State) -> None:
    if st.seq % 6 == 0:  # 10 Hz, as a camera beside a 60 Hz twin
        rec.write_frame("front", CameraFrame.from_image(fake_real_frame(st), st.seq, 0.0,
                                                        sim_time=st.sim_time))


@pytest.fixture(scope="module")
def scene():
    return load_scene("pusht.yaml")


@pytest.fixture(scope="module")
def demo_dir(scene, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("demos")
    record_expert_demos(scene, STARTS, d, max_sim_s=3.0, on_state=add_front_frames)
    return d


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


def image_demos(demo_dir: Path, cache_dir: Path, repr: str, camera: str):
    if repr == "real":
        return load_demos(demo_dir, True, camera, SIZE)
    return with_images(load_demos(demo_dir, True), rendered_images(demo_dir, camera, SIZE,
                                                                   cache_dir))


@pytest.fixture(scope="module")
def runs(demo_dir, cache_dir, one_thread, tmp_path_factory) -> dict[str, tuple[Path, list]]:
    out = {}
    for repr in ("static", "wrist", "real"):
        cfg = PolicyConfig(repr=repr, **TINY)
        run = tmp_path_factory.mktemp(f"run-{repr}")
        res = train(cfg, build_dataset(image_demos(demo_dir, cache_dir, repr, cfg.camera), cfg),
                    run, STEPS, EVERY, progress=None)
        out[repr] = (run, res.losses)
    return out


def test_the_encoder_is_resnet18_with_torchvision_names_and_group_norm():
    net = ResNet18()
    names = set(net.state_dict())
    assert {"conv1.weight", "bn1.weight", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
            "layer2.0.downsample.1.weight", "layer4.1.bn2.bias"} <= names
    # torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in its fc layer
    assert sum(p.numel() for p in net.parameters()) == 11_689_512 - 513_000
    gns = [m for m in net.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert gns and all(g.num_groups == g.num_channels // 16 for g in gns)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert ImageEncoder(64, 16)(torch.zeros(2, 64, 64, 3, dtype=torch.uint8)).shape == (2, 64)


def test_batched_renders_equal_one_world_renders(scene):
    model = build(scene)
    st = make_state(model, 3)
    st.reset_world(1, body_pos=np.array([[0.5, 0.1, 0.02]]))
    st.reset_world(2, q=scene.robot.q_init + 0.1)
    o = st.observe()
    cam = find_camera(scene, "wrist")
    one = SceneRenderer(scene, model.mjm, model.idx, [cam])
    many = BatchCameraRenderer(scene, model.mjm, model.idx, cam, 3, gaussians=one.g)
    imgs = many.render(o.link_pos, o.link_quat)
    for w in range(3):
        assert np.array_equal(imgs[w], one.render(o.link_pos[w], o.link_quat[w])[0])
    assert np.abs(imgs[0].astype(int) - imgs[2]).mean() > 1  # the arm moved the wrist camera


def test_demo_renders_are_cached_by_demos_camera_and_size(demo_dir, cache_dir, scene):
    imgs = rendered_images(demo_dir, "wrist", SIZE, cache_dir)
    demos = load_demos(demo_dir, True)
    assert sorted(imgs) == sorted(d.name for d in demos)
    for d in demos:
        di = imgs[d.name]
        assert di.images.shape[1:] == (*SIZE, 3) and len(di.index) == len(d.t)
        assert np.all(np.diff(di.index) >= 0)
        # at the camera's 10 Hz: one render per 6 states of a 60 Hz twin
        assert abs(len(di.images) - len(d.t) / 6) <= 1
    # a second call finds the cache; another camera or size is another file
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "render-demos", "--demos",
                        str(demo_dir), "--camera", "wrist", "--size", "64x64", "--cache-dir",
                        str(cache_dir)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and '"cached": true' in r.stdout, r.stderr[-2000:]
    # the cached render of a state is the twin's render of that state, resized
    d = demos[0]
    k = int(imgs[d.name].index[30])  # the first state that sees render k is the one rendered
    i = int(np.nonzero(imgs[d.name].index == k)[0][0])
    model = build(scene)
    st = make_state(model, 1)
    st.reset_world(0, q=d.q[i], body_pos=d.body_pos[i], body_quat=d.body_quat[i])
    o = st.observe()
    ref = SceneRenderer(scene, model.mjm, model.idx, [find_camera(scene, "wrist")])
    want = resize(ref.render(o.link_pos[0], o.link_quat[0])[0], SIZE)
    assert np.array_equal(imgs[d.name].images[k], want)
    meta, _ = load_cache(next(cache_dir.glob("renders-*-wrist-64x64.npz")))
    assert meta["camera"] == "wrist" and meta["size"] == [64, 64]


def test_render_demos_refuses_an_unknown_camera(demo_dir, cache_dir):
    with pytest.raises(ValueError, match="no camera 'nope'"):
        rendered_images(demo_dir, "nope", SIZE, cache_dir)


def test_real_frames_pair_each_state_with_the_newest_frame(demo_dir):
    demos = load_demos(demo_dir, True, "front", SIZE)
    for d in demos:
        assert d.images.images.shape[1:] == (*SIZE, 3)
        assert abs(len(d.images.images) - len(d.t) / 6) <= 1
    with pytest.raises(ValueError, match="no frames of camera 'left'"):
        load_demos(demo_dir, True, "left", SIZE)


@pytest.mark.parametrize("repr", ["static", "wrist", "real"])
def test_image_policy_trains_and_round_trips(repr, runs, demo_dir, cache_dir, tmp_path):
    run, losses = runs[repr]
    assert np.mean(losses[-10:]) < 0.8 * np.mean(losses[:5]), losses
    ckpt = last_checkpoint(run)
    blob = load_checkpoint(ckpt)
    cfg = blob["config"]
    assert cfg.repr == repr and cfg.image_size == SIZE and cfg.obs_dim == 14 + 64
    # same samples after a save/load round trip, for the same seed and image
    d = image_demos(demo_dir, cache_dir, repr, cfg.camera)[0]
    img = d.images.images[d.images.index[10]]
    a = Policy.from_checkpoint(ckpt).sample(d.q[10], d.q_des[10], seed=5, image=img)
    torch.save(torch.load(ckpt, weights_only=True), tmp_path / "copy.pt")
    b = Policy.from_checkpoint(tmp_path / "copy.pt").sample(d.q[10], d.q_des[10], seed=5,
                                                              image=img)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, Policy.from_checkpoint(ckpt).sample(d.q[10], d.q_des[10],
                                                                     seed=6, image=img))
    # a native-size image is resized by the same rule as the training images
    with pytest.raises(ValueError, match="needs the"):
        Policy.from_checkpoint(ckpt).sample(d.q[10], d.q_des[10], seed=5)


def test_checkpoints_of_another_repr_camera_or_size_are_refused(runs, demo_dir, cache_dir,
                                                                one_thread):
    ckpt = last_checkpoint(runs["wrist"][0])
    with pytest.raises(CheckpointMismatch, match="representation 'wrist', not 'static'"):
        Policy.from_checkpoint(ckpt, repr="static")
    with pytest.raises(CheckpointMismatch, match="camera 'wrist', not 'top'"):
        Policy.from_checkpoint(ckpt, camera="top")
    with pytest.raises(CheckpointMismatch, match="images of 64x64, not 96x96"):
        Policy.from_checkpoint(ckpt, image_size=(96, 96))
    # resuming a run of another camera or image size into the same folder is refused
    cfg = PolicyConfig(repr="wrist", **TINY)
    data = build_dataset(image_demos(demo_dir, cache_dir, "wrist", "wrist"), cfg)
    for other in (dict(TINY, camera="top"), dict(TINY, image_size=(96, 96))):
        with pytest.raises(CheckpointMismatch, match="shape differs"):
            train(PolicyConfig(repr="wrist", **other), data, runs["wrist"][0], STEPS + 1,
                  EVERY, progress=None)
    r = subprocess.run([sys.executable, "-m", "realissim.clients.policy_runner", "--connect",
                        "tcp/127.0.0.1:9", "--checkpoint", str(ckpt), "--repr", "static"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not 'static'" in r.stderr, r.stderr[-2000:]


def test_train_cli_renders_and_trains_an_image_policy(demo_dir, cache_dir, tmp_path):
    out = tmp_path / "run"
    rc = train_main(["--demos", str(demo_dir), "--repr", "static", "--out", str(out),
                     "--steps", "3", "--ckpt-every", "3", "--batch", "4", "--channels", "32,64",
                     "--cond-dim", "64", "--vision-width", "16", "--image-size", "64x64",
                     "--cache-dir", str(cache_dir), "--include-failed", "--quiet"])
    assert rc == 0
    assert load_checkpoint(last_checkpoint(out))["config"].camera == "top"
    assert any(cache_dir.glob("renders-*-top-64x64.npz"))
    rc = train_main(["--demos", str(demo_dir), "--repr", "static", "--out", str(out),
                     "--steps", "4", "--image-size", "64x64", "--vision-width", "32",
                     "--channels", "32,64", "--cond-dim", "64", "--cache-dir", str(cache_dir),
                     "--include-failed", "--quiet"])
    assert rc == 3  # a checkpoint of another encoder width is not resumed


def test_camera_problems_are_named():
    scene = {"cameras": [{"name": "front", "real": True}, {"name": "wrist", "real": False}]}
    assert camera_problem(scene, "wrist", "wrist") is None
    assert camera_problem(scene, "real", "front") is None
    assert "no camera 'top'" in camera_problem(scene, "static", "top")
    assert "is virtual" in camera_problem(scene, "real", "wrist")
    assert "is a real camera" in camera_problem(scene, "static", "front")


def test_runner_with_a_wrist_policy_moves_the_twin(runs, scene, one_thread):
    policy = Policy.from_checkpoint(last_checkpoint(runs["wrist"][0]))
    d = Daemon("--mode", "offline", "--renders", "on")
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
        runner = PolicyRunner(s, d.keys, policy, RunnerConfig(period_s=0.5, max_s=2.0,
                                                              stop_progress=1.0))
        assert runner.image_key == d.keys.render("wrist")
        done = threading.Thread(target=runner.run)
        done.start()
        done.join(180)
        assert not done.is_alive(), "the runner did not stop"
        res = runner.result
        seen = states.snapshot()
    finally:
        if states is not None:
            states.close()
        s.close()
        assert d.stop() == 0, d.output()[-3000:]
    assert res.reason in ("timeout", "progress"), res.reason
    assert res.chunks >= 2
    sent = {t.id for t in res.sent}
    ours = [m for m in seen if m.traj_id in sent]
    assert ours, "the twin never ran one of the runner's chunks"
    assert np.linalg.norm(ours[-1].q - scene.robot.q_init) > 0.01  # the arm moved


def test_eval_renders_all_worlds_for_an_image_policy(runs, scene, one_thread):
    model = build(scene)
    ckpt = last_checkpoint(runs["wrist"][0])
    eps = episodes_for(STARTS, 1, seed=3)
    cfg = EvalConfig(max_sim_s=1.0)
    pol = load_checkpoint_policy(ckpt, scene_hash=scene.hash, body_names=model.body_names,
                                 tick_dt=model.dt)
    assert pol.camera == "wrist"
    both = evaluate(model, pol, eps, nworld=2, config=cfg)
    alone = evaluate(model, pol, eps[1:], nworld=1, config=cfg)
    assert len(both.outcomes) == 2 and both.world_ticks > 0
    # each world's noise is its episode's: batching does not change the outcome
    assert both.outcomes[1].pos_err == pytest.approx(alone.outcomes[0].pos_err, abs=1e-4)
    assert both.outcomes[1].max_progress == pytest.approx(alone.outcomes[0].max_progress,
                                                          abs=1e-4)
    with pytest.raises(CheckpointMismatch, match="scene"):
        load_checkpoint_policy(ckpt, scene_hash="0000000000000000")
