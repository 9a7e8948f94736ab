"""The state representation's orientation: the quaternion, or the continuous matrix columns."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from realissim.policy.cfm.checkpoint import CheckpointMismatch, load_checkpoint
from realissim.policy.cfm.config import PolicyConfig
from realissim.policy.cfm.dataset import ChunkDataset, observation
from realissim.policy.cfm.train import train
from realissim.protocol.limits import DOF

Q = np.zeros(DOF)
POS = np.array([0.5, 0.0, 0.02])


def _quat(yaw_deg: float, tilt_deg: float = 0.0) -> np.ndarray:
    """(w, x, y, z) of a yaw about z, then a tilt about the new x (MuJoCo's convention)."""
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.radians([yaw_deg, tilt_deg, 0.0]), "zxy")
    return q


def _matrix(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3)


def test_matrix6_is_the_rotation_matrix_s_first_two_columns():
    for yaw, tilt in ((0, 0), (37, 0), (-150, 12), (179, -30)):
        q = _quat(yaw, tilt)
        want = _matrix(q)
        for sign in (1, -1):  # both quaternions of one rotation give one observation
            got = observation(Q, Q, POS, sign * q, "matrix6")[2 * DOF + 3:]
            np.testing.assert_allclose(got, np.concatenate([want[:, 0], want[:, 1]]),
                                       atol=1e-12)


def test_only_matrix6_is_continuous_where_the_yaw_wraps():
    a, b = _quat(179.9), _quat(-179.9)  # 0.2 deg apart
    jump = {r: np.abs(observation(Q, Q, POS, a, r) - observation(Q, Q, POS, b, r)).max()
            for r in ("quat", "matrix6")}
    assert jump["matrix6"] < 0.01
    assert jump["quat"] > 1.9  # w >= 0 flips the z component from +1 to -1
    assert observation(Q, Q, POS, a, "quat").shape == (2 * DOF + 7,)
    assert observation(Q, Q, POS, a, "matrix6").shape == (2 * DOF + 9,)
    with pytest.raises(ValueError, match="rotation"):
        observation(Q, Q, POS, a, "euler")
    with pytest.raises(ValueError, match="rotation"):
        PolicyConfig(rotation="euler")


def test_a_checkpoint_is_loaded_only_with_its_own_rotation(tmp_path):
    cfg = PolicyConfig(channels=(16, 32), cond_dim=32, rotation="matrix6")
    assert cfg.obs_dim == 2 * DOF + 9
    rng = np.random.default_rng(0)
    data = ChunkDataset(rng.normal(size=(64, cfg.obs_dim)),
                        rng.normal(size=(64, cfg.chunk, cfg.action_dim)), np.zeros(64, int),
                        "test")
    res = train(cfg, data, tmp_path, 2, 2, progress=None)
    assert load_checkpoint(res.checkpoints[-1], config=cfg)["config"].rotation == "matrix6"
    with pytest.raises(CheckpointMismatch, match="rotation"):
        load_checkpoint(res.checkpoints[-1], config=PolicyConfig(channels=(16, 32), cond_dim=32))
