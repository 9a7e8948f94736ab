"""realissim-capture: calibrated views from the camera streams (the lab here), masks by colour,
and a scene built from what it wrote."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import yaml

from realissim.clients.capture import ColorMask, parse_mask
from realissim.clients.lab import Lab
from realissim.clients.lab.config import load_config
from realissim.protocol.capture import load_capture
from realissim.protocol.session import open_session

from .conftest import free_port
from .test_lab import start_lab, stop_lab

BLOCK = "#c23d30"  # the lab T-block's colour (0.76, 0.24, 0.19)


def test_hue_mask_matches_the_lab_segmentation():
    cfg = load_config().with_overrides(width=240, height=135, shadows=False)
    with Lab(cfg) as lab:
        lab.world.set_block_pose((0.55, 0.02), math.radians(30))
        cap = lab.capture()  # masks from the lab renderer's segmentation
    mask = parse_mask(f"tblock={BLOCK}", 15.0)
    for v in cap.views:
        truth, got = v.masks["tblock"], mask(v.rgb)
        iou = (got & truth).sum() / (got | truth).sum()
        assert truth.sum() > 50 and iou >= 0.85, (v.name, iou)


@pytest.mark.parametrize("text, why", [
    ("tblock=#808080", "grey colour has no hue"),
    ("tblock", "want NAME=#rrggbb"),
    ("tblock=1,2", "three numbers"),
])
def test_bad_masks_are_refused(text, why):
    with pytest.raises(ValueError, match=why):
        parse_mask(text, 15.0)
    assert isinstance(parse_mask("b=0.1,0.2,0.9", 10.0), ColorMask)


def _capture(port: int, twin: str, out, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "realissim.clients.capture", "--connect",
           f"tcp/127.0.0.1:{port}", "--twin", twin, "--out", str(out), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_capture_from_the_lab_streams_builds_the_block(tmp_path):
    port = free_port()
    router = open_session("router", listen=[f"tcp/127.0.0.1:{port}"])
    lab = None
    try:
        # nothing publishes yet: a clear refusal, not a hang
        r = _capture(port, "cap", tmp_path / "none", "--once", "--frames-wait", "1")
        assert r.returncode == 1 and "no frame with calibration" in r.stderr, r.stderr
        lab = start_lab(port, "cap", "--fps", "5", "--width", "480", "--height", "270")
        r = _capture(port, "cap", tmp_path / "cap", "--once", "--mask", f"tblock={BLOCK}",
                     "--frames-wait", "60")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "wrote" in r.stdout and "tblock" in r.stdout
    finally:
        if lab is not None:
            stop_lab(lab)
        router.close()
    cfg = load_config()
    cap = load_capture(tmp_path / "cap")
    assert sorted(v.name for v in cap.views) == sorted(c.name for c in cfg.cameras)
    for v in cap.views:
        c = cfg.camera(v.name)
        assert v.size == (480, 270) and v.depth is None
        assert np.allclose(v.T_world_cam, c.T_world_cam)
        sx = 480 / c.width
        assert v.K[0, 0] == pytest.approx(c.K[0][0] * sx, rel=1e-6)
        assert 0.002 < v.masks["tblock"].mean() < 0.2
        # the lab's arm state came with the frames: the view knows where the arm was
        assert v.robot_q is not None and np.allclose(v.robot_q, cfg.robot.q_init, atol=0.02)
    # the lab's block rests where its config puts it; the built body's frame sits at the
    # T's area centroid (no depth here: the visual hull of three views, ground from calibration)
    out = tmp_path / "scene"
    b = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "scene", "build",
                        str(tmp_path / "cap"), "--out", str(out), "--ground", "calibration"],
                       capture_output=True, text=True, timeout=600)
    assert b.returncode == 0, b.stdout + b.stderr
    built = yaml.safe_load((out / "entries.yaml").read_text())["bodies"][0]
    k = cfg.block
    a_bar, a_stem = k.bar[0] * k.bar[1], k.stem[0] * k.stem[1]
    cy = (a_bar * k.bar[1] / 2 - a_stem * k.stem[1] / 2) / (a_bar + a_stem)
    yaw = math.radians(k.init_yaw_deg)
    truth = np.array(k.init_xy) + cy * np.array([-math.sin(yaw), math.cos(yaw)])
    pos = np.array(built["init_pose"]["pos"][:2])
    # measured 4.6 mm: three views' hull without depth stays fat where no view looks along a
    # wall, and the hue mask misses the walls in shadow (with depth and the lab's segmentation,
    # test_scenebuild gets 0.3 mm)
    assert np.linalg.norm(pos - truth) < 0.008, (pos, truth)
