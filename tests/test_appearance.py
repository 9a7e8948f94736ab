"""Appearance fitted to the lab's views: the fitted Gaussians match a held-out camera, the
twin renders with the appearance file, and a bad file is refused by name."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import yaml

from realissim.clients.lab import Lab
from realissim.clients.lab.config import CameraCal, load_config
from realissim.twind.physics.model import build_model
from realissim.twind.render.gaussians import (
    build_scene_gaussians,
    load_appearance,
    save_appearance,
)
from realissim.twind.scene import SceneError, load_scene, look_at, parse_scene
from realissim.twind.scenebuild.appearance import AppearanceOptions, fit_appearance, psnr
from realissim.twind.scenebuild.capture import Capture, View, save_capture

POSE = (0.56, 0.03, math.radians(23.0))  # the block's true pose (x, y, yaw)
W, H = 240, 135
# a 4th camera the fit never sees, between the lab's front and left cameras
HOLD_EYE, HOLD_TARGET = (0.93, 0.35, 0.62), (0.55, 0.0, 0.0)
ITERS = 150


def lab_capture(pose) -> Capture:
    """The lab's three cameras and a held-out fourth at 240x135, the block at ``pose``,
    the arm at q_init: RGB and the block's mask from the lab's renderer."""
    cfg = load_config()
    T = look_at(np.array(HOLD_EYE), np.array(HOLD_TARGET), np.array([0.0, 0.0, 1.0]))
    c0 = cfg.cameras[0]
    hold = CameraCal("hold", c0.width, c0.height, np.array(c0.K), T)
    cfg = dataclasses.replace(cfg, cameras=cfg.cameras + (hold,))
    cfg = cfg.with_overrides(width=W, height=H, shadows=False)
    with Lab(cfg) as lab:
        lab.world.set_block_pose(pose[:2], pose[2])
        views = lab.capture().views
    # as a camera stream delivers it: no segmentation beyond the block's mask, no arm state
    for v in views:
        v.known, v.robot_q = None, None
    return Capture(views)


def scene_text(pose, **extra) -> str:
    """The shipped scene as a build of this capture leaves it: the lab table's extent and
    the block at its captured pose."""
    d = yaml.safe_load(load_scene("pusht").source)
    cfg = load_config()
    d["ground"].update(center=list(cfg.table.center),
                       size=[s / 2 for s in cfg.table.size])
    d["bodies"][0]["init_pose"] = {"pos": [pose[0], pose[1], 0.0],
                                   "yaw_deg": math.degrees(pose[2])}
    d.update(extra)
    return yaml.safe_dump(d, sort_keys=False)


@pytest.fixture(scope="module")
def capture() -> Capture:
    return lab_capture(POSE)


@pytest.fixture(scope="module")
def scene():
    return parse_scene(scene_text(POSE), "pusht-lab.yaml")


@pytest.fixture(scope="module")
def fit(capture, scene):
    return fit_appearance(capture, scene, AppearanceOptions(iters=ITERS, holdout=["hold"],
                                                            progress=False))


def test_fitted_gaussians_match_the_held_out_view(fit):
    assert not fit.links_fitted  # one arm pose: the links' colours only
    assert fit.train == ["front", "left", "right"] and fit.holdout == ["hold"]
    for n in fit.views:  # the procedural look (flat colours, grey sky) is far off
        assert fit.psnr_after[n] > fit.psnr_before[n] + 10, (n, fit.psnr_before, fit.psnr_after)
    for n in fit.train:
        assert fit.psnr_after[n] >= 28.0, fit.psnr_after
    # the held-out camera, whole image (measured 28.7 dB; 8-10 dB procedural) and over the
    # pixels showing what the training views showed (87 % of its image; 31.5 dB): the rest
    # is the upper arm and a table corner no training camera sees
    assert fit.psnr_after["hold"] >= 28.0, fit.psnr_after
    assert fit.seen_fraction["hold"] >= 0.8, fit.seen_fraction
    assert fit.psnr_seen["hold"] >= 30.0, fit.psnr_seen
    assert fit.loss[-1] < 0.5 * fit.loss[0]
    # the block's Gaussians stayed on the block (bounded offsets, body frame)
    tb = fit.parts["tblock"]
    assert np.abs(tb.mean[:, 2]).max() < 0.03 and len(tb) > 100
    assert np.median(tb.color, axis=0)[0] > 2 * np.median(tb.color, axis=0)[1]  # red


def arm_poses_capture(qs, tag: str, w: int = 160, h: int = 90) -> list[View]:
    """The lab's three cameras with the arm teleported to each of ``qs`` (views named
    ``<camera><tag><k>``, each with its ``robot_q``), the block at POSE."""
    cfg = load_config().with_overrides(width=w, height=h, shadows=False)
    views = []
    with Lab(cfg) as lab:
        lab.world.set_block_pose(POSE[:2], POSE[2])
        for k, q in enumerate(qs):
            lab.world.set_arm_q(q)
            views += lab.capture(tag=f"{tag}{k}").views
    return views


def test_views_at_several_arm_poses_fit_the_links_shapes(scene, tmp_path):
    """Three arm poses show every link from several sides: fitting the links' offsets,
    scales, rotations and opacity (not only colour) matches views of the arm at a fourth,
    held-out pose better (measured +1.4 to +2.0 dB at 160x90, 60 iterations)."""
    from realissim.twind.scenebuild.capture import load_capture

    q0 = np.array(load_config().robot.q_init)
    train_q = [q0, q0 + [0.5, 0, 0, 0, 0, 0, 0], q0 + [-0.5, 0.2, 0, 0.2, 0, 0, 0]]
    views = arm_poses_capture(train_q, "@") + arm_poses_capture([q0 + [0.25, 0.1, 0, 0.1, 0, 0,
                                                                       0]], "#")
    save_capture(Capture(views), tmp_path / "cap")
    cap = load_capture(tmp_path / "cap")  # robot_q travels in capture.yaml
    assert all(np.allclose(a.robot_q, b.robot_q) for a, b in zip(cap.views, views))
    hold = [v.name for v in views if "#" in v.name]
    fits = {fl: fit_appearance(cap, scene, AppearanceOptions(iters=60, holdout=hold,
                                                             progress=False, fit_links=fl))
            for fl in (None, False)}
    assert fits[None].links_fitted and not fits[False].links_fitted
    for n in hold:
        gain = fits[None].psnr_after[n] - fits[False].psnr_after[n]
        assert gain > 0.7, (n, fits[None].psnr_after[n], fits[False].psnr_after[n])


def test_fit_is_deterministic(capture, scene):
    opts = AppearanceOptions(iters=2, holdout=["hold"], progress=False)
    a, b = fit_appearance(capture, scene, opts), fit_appearance(capture, scene, opts)
    for k in a.parts:
        assert np.array_equal(a.parts[k].color, b.parts[k].color)
        assert np.array_equal(a.parts[k].mean, b.parts[k].mean)


def test_twin_renders_with_the_appearance_file(fit, capture, tmp_path):
    from realissim.twind.scenebuild.appearance import twin_poses
    from realissim.twind.views import SceneRenderer

    save_appearance(fit.parts, tmp_path / "appearance" / "lab.npz")
    (tmp_path / "scene.yaml").write_text(scene_text(POSE, appearance="appearance/lab.npz"))
    s = load_scene(tmp_path / "scene.yaml")
    assert s.appearance == str(tmp_path / "appearance" / "lab.npz")
    model, idx = build_model(s)
    g = build_scene_gaussians(s, model, idx)
    for part in ("tblock", "table", "panda_link5", "background"):
        assert np.allclose(g.color[g.parts[part]], fit.parts[part].color, atol=1e-6)
        assert np.allclose(g.mean[g.parts[part]], fit.parts[part].mean, atol=1e-6)
    assert (g.body[g.parts["background"]] == 0).all()
    assert (g.body[g.parts["tblock"]] == idx.body_ids[0]).all()
    # the twin's own renderer (as the daemon's views use it) reproduces the fit's render
    hold = next(v for v in capture.views if v.name == "hold")
    cam = dataclasses.replace(s.cameras[0], name="hold", width=W, height=H, K=hold.K,
                              T=hold.T_world_cam)
    pos, quat = twin_poses(s, model, idx, None)
    img = SceneRenderer(s, model, idx, [cam], gaussians=g).render(pos, quat)[0]
    assert psnr(img, fit.after["hold"]) > 40
    # the procedural twin is untouched by the file's absence
    s0 = parse_scene(scene_text(POSE), "p.yaml")
    g0 = build_scene_gaussians(s0, model, idx)
    assert "background" not in g0.parts
    assert not np.allclose(g0.color[g0.parts["tblock"]], g.color[g.parts["tblock"]])
    # the scene's identity covers the file's content (checkpoints of image policies name it)
    assert s0.hash == parse_scene(scene_text(POSE), "q.yaml").hash
    f = tmp_path / "appearance" / "lab.npz"
    before = s.hash
    other = dict(fit.parts)
    other["tblock"] = dataclasses.replace(other["tblock"], color=other["tblock"].color * 0.9)
    save_appearance(other, f)
    assert load_scene(tmp_path / "scene.yaml").hash != before


def test_bad_or_missing_appearance_file_is_a_scene_error(fit, scene, tmp_path):
    with pytest.raises(SceneError, match="appearance: no such file"):
        parse_scene(scene_text(POSE, appearance="appearance/none.npz"), "s.yaml", tmp_path)
    model, idx = build_model(scene)

    def build_with(path):
        s = parse_scene(scene_text(POSE, appearance=str(path)), "s.yaml", tmp_path)
        return build_scene_gaussians(s, model, idx)

    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not an npz")
    with pytest.raises(SceneError, match="not a readable npz"):
        build_with(junk)
    np.savez(tmp_path / "untagged.npz", **{"tblock/mean": np.zeros((2, 3))})
    with pytest.raises(SceneError, match="format"):
        build_with(tmp_path / "untagged.npz")
    parts = dict(fit.parts)
    parts["ghost"] = parts["tblock"]
    save_appearance(parts, tmp_path / "ghost.npz")
    with pytest.raises(SceneError, match=r"parts \['ghost'\] are not in this scene"):
        build_with(tmp_path / "ghost.npz")
    t = fit.parts["tblock"]
    bad = dataclasses.replace(t, color=t.color[:-1])
    save_appearance({"tblock": bad}, tmp_path / "short.npz")
    with pytest.raises(SceneError, match=r"tblock/color must be finite with shape"):
        load_appearance(tmp_path / "short.npz")
    neg = dataclasses.replace(t, scale=-t.scale)
    save_appearance({"tblock": neg}, tmp_path / "neg.npz")
    with pytest.raises(SceneError, match="scales > 0"):
        build_with(tmp_path / "neg.npz")


def test_cli_writes_appearance_scene_and_report(capture, tmp_path):
    from realissim.twind.cli import main

    save_capture(capture, tmp_path / "cap")
    (tmp_path / "s.yaml").write_text(scene_text(POSE))
    out = tmp_path / "out"
    assert main(["scene", "appearance", str(tmp_path / "cap"), "--scene",
                 str(tmp_path / "s.yaml"), "--out", str(out), "--iters", "3", "--holdout",
                 "hold", "--quiet"]) == 0
    s = load_scene(out / "scene.yaml")
    assert s.appearance and "tblock" in load_appearance(s.appearance)
    rep = yaml.safe_load((out / "appearance_report" / "psnr.yaml").read_text())
    assert rep["views"]["hold"]["role"] == "held-out"
    assert rep["views"]["front"]["psnr_after_db"] > rep["views"]["front"]["psnr_before_db"]
    import cv2

    img = cv2.imread(str(out / "appearance_report" / "hold.png"))
    assert img.shape == (H, 3 * W, 3)
    # the same report as a Rerun recording: view, procedural, fitted, difference per view
    from .test_viz import rrd_entities

    ents = rrd_entities(out / "appearance_report" / "appearance.rrd")
    assert {f"hold/{k}" for k in ("view", "procedural", "fitted", "difference")} <= ents
    # bad input: a clear message and exit 2
    assert main(["scene", "appearance", str(tmp_path / "cap"), "--scene",
                 str(tmp_path / "s.yaml"), "--out", str(out), "--holdout", "nope"]) == 2
    assert main(["scene", "appearance", str(tmp_path / "none"), "--scene",
                 str(tmp_path / "s.yaml"), "--out", str(out)]) == 2
