"""The pose controller: a PID on the pose error between estimate and twin, as a wrench.

Gains are accelerations (scaled by each body's mass and inertia); the integral
overcomes static friction and bleeds off inside a deadband; the wrench is clamped to
``max_force`` / ``max_torque``. Plain numpy, one call per body per tick.
"""

from __future__ import annotations

import numpy as np

from realissim.protocol.poses import quat_conj, quat_mul, quat_to_matrix, quat_to_rotvec

from ..scene import CorrectionConfig


class PoseController:
    """PID of ``nb`` corrected bodies; holds their error integrals."""

    def __init__(self, cfg: CorrectionConfig, dt: float, mass: np.ndarray, inertia: np.ndarray,
                 iquat: np.ndarray, dof_mask: np.ndarray):
        self.cfg, self.dt = cfg, float(dt)
        self.mass = np.asarray(mass, np.float64)  # (nb,)
        self.inertia = np.asarray(inertia, np.float64)  # (nb, 3) principal, body frame
        self.iquat = np.asarray(iquat, np.float64)  # (nb, 4) principal axes in the body frame
        self.dof_mask = np.asarray(dof_mask, np.float64)  # (nb, 6) 1 = corrected DOF
        self.integral = np.zeros((len(self.mass), 6))

    def reset(self) -> None:
        """Forget the integrals (the estimate restarts from the twin)."""
        self.integral[:] = 0.0

    def wrench(self, k: int, est_com: np.ndarray, est_quat: np.ndarray, com: np.ndarray,
               quat: np.ndarray, vel: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """(6,) world wrench at body ``k``'s COM pulling its pose (com, quat) to the estimate."""
        cfg = self.cfg
        dp = est_com - com
        dth = quat_to_rotvec(quat_mul(est_quat, quat_conj(quat)))
        mask = self.dof_mask[k]
        err = np.concatenate([dp, dth]) * mask
        dp, dth = err[:3], err[3:]
        # inside the deadband the integral bleeds off, so a converged body is not left
        # preloaded against static friction (it would jump when touched)
        settled = np.concatenate([np.full(3, np.linalg.norm(dp) < 1e-3),
                                  np.full(3, np.linalg.norm(dth) < np.deg2rad(0.5))])
        integral = np.where(settled, 0.9 * self.integral[k], self.integral[k] + err * self.dt)
        integral = np.clip(integral, -cfg.integral_limit, cfg.integral_limit)
        self.integral[k] = integral
        acc = (cfg.kp_force * dp + cfg.ki_force * integral[:3] - cfg.kd_force * vel) * mask[:3]
        alpha = (cfg.kp_torque * dth + cfg.ki_torque * integral[3:]
                 - cfg.kd_torque * omega) * mask[3:]
        force = self.mass[k] * acc
        # world inertia: R diag(I) R^T, R the principal axes in the world
        R = quat_to_matrix(quat_mul(quat, self.iquat[k]))
        torque = R @ (self.inertia[k] * (R.T @ alpha))
        f_n, t_n = np.linalg.norm(force), np.linalg.norm(torque)
        if f_n > cfg.max_force:
            force *= cfg.max_force / f_n
        if t_n > cfg.max_torque:
            torque *= cfg.max_torque / t_n
        return np.concatenate([force, torque])
