"""The one Panda kinematics (Pinocchio) against the twin's MuJoCo model, base moved and not."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from realissim.policy.kinematics import LINKS, KinematicsError, PandaKinematics, polyline
from realissim.protocol.limits import Q_MAX, Q_MIN
from realissim.twind.describe import describe_scene
from realissim.twind.physics.model import build_model, panda_urdf
from realissim.twind.scene import load_scene, parse_scene

MOVED_BASE = "base: {pos: [0.1, -0.05, 0.02], yaw_deg: 30}"


@pytest.fixture(scope="module", params=["shipped", "moved base"])
def scene(request):
    s = load_scene("pusht")
    if request.param == "shipped":
        return s
    text = s.source.replace("base: {pos: [0.0, 0.0, 0.0], yaw_deg: 0}", MOVED_BASE)
    assert MOVED_BASE in text
    return parse_scene(text, s.path)


def test_links_and_tip_agree_with_the_twin_model(scene):
    m, idx = build_model(scene)
    d = mujoco.MjData(m)
    kin = PandaKinematics.from_scene(describe_scene(scene))  # works from the description
    local = np.array([0.0, 0.0, scene.robot.tool.tip_offset])
    rng = np.random.default_rng(5)
    for q in [scene.robot.q_init, *rng.uniform(Q_MIN, Q_MAX, (20, 7))]:
        d.qpos[idx.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        poses = kin.link_poses(q)
        for link in LINKS:
            b = idx.link_ids[link]
            assert np.allclose(poses[link][0], d.xpos[b], atol=1e-9), link
            assert np.allclose(poses[link][1], d.xmat[b].reshape(3, 3), atol=1e-9), link
        b = idx.tool_body
        assert np.allclose(kin.tip(q), d.xpos[b] + d.xmat[b].reshape(3, 3) @ local, atol=1e-9)


def test_ik_reaches_tips_with_the_tool_down(scene):
    kin = PandaKinematics.from_scene(scene)
    q0 = scene.robot.q_init
    tips = polyline([kin.tip(q0), [0.55, -0.1, 0.06], [0.55, -0.1, 0.0125]], 30)
    qs = kin.solve_path(tips, q0)
    for q, t in zip(qs, tips):
        assert np.linalg.norm(kin.tip(q) - t) < 1e-3
        assert kin.tip_pose(q).rotation[2, 2] < -0.999  # tool z axis points down
        assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX)
    with pytest.raises(KinematicsError, match="not reachable"):
        kin.solve_path([[2.0, 0.0, 0.0]], q0)


def test_bad_input_is_named():
    kin = PandaKinematics()
    with pytest.raises(KinematicsError, match="shape"):
        kin.tip(np.zeros(6))
    with pytest.raises(KinematicsError, match="NaN"):
        kin.tip(np.full(7, np.nan))
    with pytest.raises(KinematicsError, match="target"):
        kin.solve([np.inf, 0, 0], np.zeros(7))
    with pytest.raises(KinematicsError, match="not a frame"):
        PandaKinematics(tool_link="panda_hnd")


_WITHOUT_ERD = """
import sys, json, importlib.abc
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "example_robot_data":
            raise ImportError("blocked: " + name)
sys.meta_path.insert(0, Block())
from realissim.policy.kinematics import PandaKinematics
k = PandaKinematics("panda_hand", 0.1)
print(json.dumps(k.tip([0.1, -0.4, 0.2, -2.0, 0.1, 1.7, 0.6]).tolist()))
"""


def test_without_example_robot_data_the_twins_urdf_gives_the_same_kinematics():
    env = dict(os.environ, REALISSIM_PANDA_URDF=panda_urdf())
    out = subprocess.run([sys.executable, "-c", _WITHOUT_ERD], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    want = PandaKinematics("panda_hand", 0.1).tip([0.1, -0.4, 0.2, -2.0, 0.1, 1.7, 0.6])
    np.testing.assert_allclose(json.loads(out.stdout.strip().splitlines()[-1]), want, atol=1e-12)
    env.pop("REALISSIM_PANDA_URDF")
    out = subprocess.run([sys.executable, "-c", _WITHOUT_ERD], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode != 0 and "example_robot_data" in out.stderr
