"""Link poses of the arm at other joints than the twin's (host MuJoCo forward kinematics).

Online, the real arm lags the twin's (it follows the twin's joints). The cameras see
the real one, so the correction compares its renders with the arm drawn where the
follower measured it; this computes those link poses.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .model import ModelIndex


class ArmPoser:
    """Forward kinematics of the robot's links alone, on a private ``MjData``."""

    def __init__(self, mjm: mujoco.MjModel, idx: ModelIndex):
        self.model = mjm
        self.data = mujoco.MjData(mjm)
        self.qpos = np.asarray(idx.arm_qpos)
        # the robot's links: every body in the tool's kinematic tree (free bodies are
        # roots of their own trees; the world body is left out)
        root = mjm.body_rootid[idx.tool_body]
        self.links = np.nonzero(mjm.body_rootid == root)[0]

    def poses(self, q: np.ndarray, link_pos: np.ndarray, link_quat: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """``link_pos``/``link_quat`` (nlink, 3/4, wxyz) with the arm's links moved to ``q``."""
        d = self.data
        d.qpos[self.qpos] = q
        mujoco.mj_kinematics(self.model, d)
        pos, quat = link_pos.copy(), link_quat.copy()
        pos[self.links] = d.xpos[self.links]
        quat[self.links] = d.xquat[self.links]
        return pos, quat
