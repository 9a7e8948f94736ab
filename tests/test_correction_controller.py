"""The pose controller alone: PID on the pose error, scaled by mass and inertia, clamped."""

from __future__ import annotations

import numpy as np
import pytest

from realissim.protocol.poses import quat_from_yaw, quat_mul, quat_to_matrix, rotvec_to_quat
from realissim.twind.correction.controller import PoseController
from realissim.twind.scene import CorrectionConfig

DT = 1 / 60
Q0 = np.array([1.0, 0.0, 0.0, 0.0])
ZERO = np.zeros(3)
PLANAR, FULL = [1, 1, 0, 0, 0, 1], [1, 1, 1, 1, 1, 1]


def controller(cfg: CorrectionConfig | None = None, mask=PLANAR, mass=0.5,
               inertia=(1e-3, 2e-3, 3e-3), iquat=Q0) -> PoseController:
    return PoseController(cfg or CorrectionConfig(), DT, np.array([mass]),
                          np.array([inertia]), np.array([iquat]), np.array([mask], float))


def test_no_error_no_motion_no_wrench():
    c = controller()
    com = np.array([0.5, 0.1, 0.02])
    w = c.wrench(0, com, Q0, com, Q0, ZERO, ZERO)
    assert np.array_equal(w, np.zeros(6))


def test_position_error_gives_mass_scaled_pid_force():
    cfg = CorrectionConfig(max_force=1e3)
    c = controller(cfg)
    dp = np.array([0.01, -0.005, 0.0])
    vel = np.array([0.02, 0.0, 0.0])
    w = c.wrench(0, dp, Q0, ZERO, Q0, vel, ZERO)
    integral = dp * DT
    acc = cfg.kp_force * dp + cfg.ki_force * integral - cfg.kd_force * vel
    assert np.allclose(w[:3], 0.5 * acc) and np.allclose(w[3:], 0)
    # the integral accumulates while the error stays
    w2 = c.wrench(0, dp, Q0, ZERO, Q0, vel, ZERO)
    assert np.allclose(w2[:3] - w[:3], 0.5 * cfg.ki_force * dp * DT)


def test_planar_bodies_ignore_height_roll_and_pitch():
    c = controller(CorrectionConfig(max_force=1e3, max_torque=1e3))
    roll = np.array([np.cos(0.1), np.sin(0.1), 0.0, 0.0])
    w = c.wrench(0, np.array([0.0, 0.0, 0.01]), roll, ZERO, Q0, np.array([0, 0, 1.0]),
                 np.array([1.0, 1.0, 0.0]))
    assert np.array_equal(w, np.zeros(6))
    full = controller(CorrectionConfig(max_force=1e3, max_torque=1e3), mask=FULL)
    w = full.wrench(0, np.array([0.0, 0.0, 0.01]), roll, ZERO, Q0, ZERO, ZERO)
    assert w[2] > 0 and w[3] > 0  # up, and rolled about x toward the estimate


def test_torque_uses_the_world_inertia():
    cfg = CorrectionConfig(max_torque=1e3)
    iquat = quat_from_yaw(0.3)
    body = quat_from_yaw(0.5)
    c = controller(cfg, mask=FULL, iquat=iquat)
    dth = np.array([0.0, 0.02, 0.0])  # the estimate is turned 0.02 rad about world y
    est = quat_mul(rotvec_to_quat(dth), body)
    w = c.wrench(0, ZERO, est, ZERO, body, ZERO, ZERO)
    alpha = cfg.kp_torque * dth + cfg.ki_torque * dth * DT
    R = quat_to_matrix(quat_mul(body, iquat))
    ref = R @ (np.array([1e-3, 2e-3, 3e-3]) * (R.T @ alpha))
    assert np.allclose(w[3:], ref) and np.allclose(w[:3], 0)


def test_wrench_is_clamped():
    cfg = CorrectionConfig(max_force=2.0, max_torque=0.1)
    c = controller(cfg, mass=10.0, inertia=(1.0, 1.0, 1.0))
    w = c.wrench(0, np.array([0.03, 0.03, 0.0]), quat_from_yaw(0.4), ZERO, Q0, ZERO, ZERO)
    assert np.linalg.norm(w[:3]) == pytest.approx(2.0)
    assert np.linalg.norm(w[3:]) == pytest.approx(0.1)
    assert w[0] > 0 and w[1] > 0 and w[5] > 0  # still toward the estimate


def test_integral_bleeds_off_when_settled_and_reset_forgets_it():
    cfg = CorrectionConfig(max_force=1e3)
    c = controller(cfg)
    for _ in range(20):
        c.wrench(0, np.array([0.005, 0.0, 0.0]), Q0, ZERO, Q0, ZERO, ZERO)
    held = c.integral[0, 0]
    assert held == pytest.approx(min(20 * 0.005 * DT, cfg.integral_limit))
    c.wrench(0, np.array([0.0005, 0.0, 0.0]), Q0, ZERO, Q0, ZERO, ZERO)  # inside 1 mm
    assert c.integral[0, 0] == pytest.approx(0.9 * held)
    c.reset()
    assert not c.integral.any()
