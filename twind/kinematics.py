"""Pusher-tip kinematics on the twin's MuJoCo model: forward position and a small IK.

Used to script pushes (tests, the scripted expert) and to pick initial poses; the
teleop client uses Pink on Pinocchio instead, which is the paper's choice.
"""

from __future__ import annotations

import mujoco
import numpy as np

from realissim.protocol.limits import Q_MAX, Q_MIN

from .physics.model import ModelIndex


class ToolKinematics:
    """Pusher-tip position and a damped least-squares IK holding the tool vertical."""

    def __init__(self, model: mujoco.MjModel, idx: ModelIndex, tip_offset: float):
        self.m, self.idx = model, idx
        self.d = mujoco.MjData(model)
        self.tip_local = np.array([0.0, 0.0, tip_offset])

    def _fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.d.qpos[self.idx.arm_qpos] = q
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)
        b = self.idx.tool_body
        R = self.d.xmat[b].reshape(3, 3)
        return self.d.xpos[b] + R @ self.tip_local, R

    def tip(self, q: np.ndarray) -> np.ndarray:
        """World position of the pusher tip for joint positions ``q``."""
        return self._fk(np.asarray(q, np.float64))[0].copy()

    def solve(self, target: np.ndarray, q0: np.ndarray, iters: int = 200,
              tol: float = 1e-4, yaw_weight: float = 0.05) -> tuple[np.ndarray, float]:
        """Joint positions putting the tip at ``target`` with the tool pointing down.

        Returns (q, residual position error in m). Joint limits are respected by
        clamping every iteration. ``q0`` seeds the solve and the null space.
        """
        q = np.clip(np.asarray(q0, np.float64).copy(), Q_MIN, Q_MAX)
        target = np.asarray(target, np.float64)
        b = self.idx.tool_body
        jp = np.zeros((3, self.m.nv))
        jr = np.zeros((3, self.m.nv))
        cols = self.idx.arm_qvel
        err = np.inf
        for _ in range(iters):
            p, R = self._fk(q)
            e_pos = target - p
            # orientation: tool z axis -> world -z; small weight on yaw of hand x
            z = R[:, 2]
            e_rot = np.cross(z, np.array([0.0, 0.0, -1.0]))
            err = float(np.linalg.norm(e_pos))
            if err < tol and np.linalg.norm(e_rot) < 1e-3:
                break
            mujoco.mj_jac(self.m, self.d, jp, jr, p, b)
            J = np.vstack([jp[:, cols], jr[:, cols]])
            e = np.concatenate([e_pos, e_rot])
            lam = 1e-3
            dq = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
            # null-space pull toward the seed keeps the elbow where it was
            N = np.eye(len(q)) - np.linalg.pinv(J) @ J
            dq += yaw_weight * N @ (np.asarray(q0) - q)
            q = np.clip(q + dq, Q_MIN, Q_MAX)
        return q, err

    def solve_path(self, tips: np.ndarray, q0: np.ndarray) -> np.ndarray:
        """Joint positions for a sequence of tip positions, each solve seeded by the last."""
        out, q = [], np.asarray(q0, np.float64)
        for p in np.asarray(tips, np.float64):
            q, err = self.solve(p, q)
            if err > 1e-3:
                raise ValueError(f"tip position {p.round(4).tolist()} is not reachable "
                                 f"(residual {err * 1e3:.1f} mm)")
            out.append(q)
        return np.array(out)


def polyline(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along a polyline through ``points``."""
    p = np.asarray(points, np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, p[:, k]) for k in range(p.shape[1])], axis=1)
