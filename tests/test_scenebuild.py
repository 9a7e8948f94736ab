"""Scene building from the lab's calibrated views: the ground plane, the T-block's sphere
body (overlap and pose against the lab's truth), and the written scene loading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from realissim.clients.lab import Lab
from realissim.clients.lab.config import load_config
from realissim.twind.scene import load_scene, parse_scene
from realissim.twind.scenebuild.bodies import principal_frame, world_spheres
from realissim.twind.scenebuild.build import BuildOptions, build_scene, merged_scene
from realissim.twind.scenebuild.capture import (
    Capture,
    CaptureError,
    View,
    load_capture,
    save_capture,
)
from realissim.twind.scenebuild.ground import fit_plane_ransac

POSE = (0.56, 0.03, math.radians(23.0))  # the block's true pose (x, y, yaw)
DEPTH_NOISE = 0.0005  # m, a structured-light sensor's at this range


def lab_capture(pose, width=480, height=270, seed=0) -> Capture:
    """The lab's views of the block at ``pose``: RGB and masks from its renderer, depth
    ray-cast on its visual geoms (with sensor noise), robot pixels marked unknown."""
    cfg = load_config().with_overrides(width=width, height=height, shadows=False)
    with Lab(cfg) as lab:
        lab.world.set_block_pose(pose[:2], pose[2])
        return lab.capture(depth_noise=DEPTH_NOISE, seed=seed)


def true_t(pts_world: np.ndarray, pose, cfg) -> np.ndarray:
    """Which world points lie inside the lab's T-block at ``pose``."""
    b = cfg.block
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = pts_world[:, :2] - pose[:2]
    x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    z = pts_world[:, 2]
    bar = (np.abs(x) <= b.bar[0] / 2) & (y >= 0) & (y <= b.bar[1])
    stem = (np.abs(x) <= b.stem[0] / 2) & (y <= 0) & (y >= -b.stem[1])
    return (bar | stem) & (z >= 0) & (z <= b.height)


@pytest.fixture(scope="module")
def capture() -> Capture:
    return lab_capture(POSE)


@pytest.fixture(scope="module")
def built(capture):
    return build_scene(capture, BuildOptions(density=0.30 / 0.0175 / 0.025))


def test_ground_plane_matches_the_lab_table(built):
    g = built.ground
    # the lab's table top is z = 0 with +z up
    assert abs(g.z) < 0.002 and abs(g.offset) < 0.002
    assert g.tilt_deg < 0.5
    # the extent is what the views saw of the 1.3 m table centred at (0.4, 0): inside it
    cfg = load_config()
    lo, hi = g.center - g.half_size, g.center + g.half_size
    t_lo = np.array(cfg.table.center) - np.array(cfg.table.size) / 2
    t_hi = np.array(cfg.table.center) + np.array(cfg.table.size) / 2
    assert (lo >= t_lo - 0.01).all() and (hi <= t_hi + 0.01).all()
    assert (g.half_size > 0.2).all()


def test_ransac_ignores_outliers():
    rng = np.random.default_rng(1)
    plane = np.column_stack([rng.uniform(-1, 1, (500, 2)), 0.3 + rng.normal(0, 5e-4, 500)])
    junk = rng.uniform(-1, 1, (300, 3))
    n, d, inl = fit_plane_ransac(np.concatenate([plane, junk]))
    n, d = (n, d) if n[2] > 0 else (-n, -d)
    assert abs(d - 0.3) < 1e-3 and math.degrees(math.acos(n[2])) < 0.5
    assert inl[:500].mean() > 0.95 and inl[500:].mean() < 0.1


def test_tblock_body_overlaps_and_poses_like_the_truth(built):
    cfg = load_config()
    (b,) = built.bodies
    # sphere volume vs the true T on a 1.5 mm grid
    lo, hi = np.array([0.35, -0.20, 0.0]), np.array([0.78, 0.25, 0.04])
    g = np.stack(np.meshgrid(*[np.arange(a, c, 0.0015) for a, c in zip(lo, hi)],
                             indexing="ij"), -1).reshape(-1, 3)
    truth = true_t(g, POSE, cfg)
    cw = world_spheres(b)
    ours = np.zeros(len(g), bool)
    for c, r in zip(cw, b.radii):
        near = np.abs(g - c).max(axis=1) <= r
        ours[near] |= np.sum((g[near] - c) ** 2, axis=1) <= r * r
    iou = (ours & truth).sum() / (ours | truth).sum()
    assert iou >= 0.8, iou
    # pose: the frame the true T's own points give (centroid, principal axes) vs ours
    tp = g[truth]
    t_pos = tp.mean(axis=0)
    t_R = principal_frame(tp, planar=True)
    assert np.linalg.norm(b.pos[:2] - t_pos[:2]) < 0.003
    dyaw = math.atan2(t_R[1, 0], t_R[0, 0]) - b.yaw
    assert abs(math.degrees((dyaw + math.pi) % (2 * math.pi) - math.pi)) < 2.0
    # the centre of mass sits at the hull's centroid, the height matches the block
    com_w = b.R @ b.com + b.pos
    assert np.linalg.norm(com_w - t_pos) < 0.003
    top = float((b.spheres[:, 2] + b.radii).max())
    assert abs(top - cfg.block.height) < 0.0015
    assert abs(b.mass - 0.30) < 0.03  # density x hull volume


def test_built_scene_loads_and_builds_physics(built, tmp_path):
    from realissim.twind.physics.model import build_model

    d = merged_scene(yaml.safe_load(load_scene("pusht").source), built)
    text = yaml.safe_dump(d, sort_keys=False, default_flow_style=None)
    s = parse_scene(text, str(tmp_path / "s.yaml"), tmp_path)
    b, bb = s.body("tblock"), built.bodies[0]
    assert np.allclose(b.radii, bb.radii, atol=1e-5) and np.allclose(b.com, bb.com, atol=1e-5)
    assert s.ground.center == pytest.approx(built.ground.center, abs=1e-4)
    m, idx = build_model(s)
    i = idx.body_ids[0]
    assert m.body_ipos[i] == pytest.approx(b.com, abs=1e-6)
    geoms = [k for k in range(m.ngeom) if m.geom_bodyid[k] == i]
    assert sorted(m.geom_size[geoms, 0]) == pytest.approx(sorted(b.radii))
    # the scene answer carries the radii, so clients (the expert, viz) see the built shape
    from realissim.protocol import SceneDescription
    from realissim.twind.describe import describe_scene

    desc = SceneDescription.decode(describe_scene(s).encode())
    assert desc.ground.center == pytest.approx(s.ground.center, abs=1e-12)
    back = desc.body("tblock")
    assert np.allclose(back.radii, b.radii) and back.radius == pytest.approx(b.radii.max())
    assert len(np.unique(np.round(back.radii, 5))) > 1


def test_capture_roundtrip_and_bad_input(capture, tmp_path):
    save_capture(capture, tmp_path / "cap")
    back = load_capture(tmp_path / "cap")
    assert [v.name for v in back.views] == [v.name for v in capture.views]
    v0, w0 = back.views[0], capture.views[0]
    assert np.array_equal(v0.masks["tblock"], w0.masks["tblock"])
    assert np.allclose(v0.depth, w0.depth, atol=1e-6) and np.allclose(v0.K, w0.K)
    bad = View("x", np.eye(3), np.eye(4), np.zeros((4, 4, 3), np.uint8),
               masks={"a": np.zeros((5, 4), bool)})
    with pytest.raises(CaptureError, match=r"view 'x'.masks\['a'\]"):
        Capture([bad]).check()
    with pytest.raises(CaptureError, match="no such file"):
        load_capture(tmp_path / "nothing")


def test_cli_builds_a_loadable_scene(capture, tmp_path):
    from realissim.twind.cli import main

    save_capture(capture, tmp_path / "cap")
    assert main(["scene", "build", str(tmp_path / "cap"), "--out", str(tmp_path / "out"),
                 "--max-spheres", "60", "--min-radius", "0.004"]) == 0
    s = load_scene(tmp_path / "out" / "scene.yaml")
    assert len(s.body("tblock").spheres) <= 60 and s.robot.q_init.shape == (7,)
    assert main(["scene", "build", str(tmp_path / "none"), "--out", str(tmp_path / "o2")]) == 2


def test_cli_build_with_appearance_writes_a_scene_that_names_it(tmp_path):
    """scene build --appearance: geometry, then the fit, into one folder the twin loads."""
    from realissim.twind.cli import main
    from realissim.twind.render.gaussians import load_appearance

    save_capture(lab_capture(POSE, width=160, height=90), tmp_path / "cap")
    out = tmp_path / "out"
    assert main(["scene", "build", str(tmp_path / "cap"), "--out", str(out), "--max-spheres",
                 "60", "--min-radius", "0.004", "--appearance", "--iters", "2"]) == 0
    s = load_scene(out / "scene.yaml")
    assert s.appearance and {"tblock", "table", "background"} <= set(load_appearance(s.appearance))
    assert (out / "appearance_report" / "psnr.yaml").is_file()
