"""Planar inverse kinematics with Pink: the pusher tip moves in a plane above the table.

The paper constrains the simulated robot "to act within a 2D plane using Pink".
The Franka is :mod:`.kinematics`' Pinocchio model (example-robot-data's URDF, the
one the twin's MuJoCo model is built from) with a ``pusher_tip`` frame on the tool
link at ``scene.robot.tool.tip_offset`` along its z axis. One call of
:meth:`PlanarIK.step` is one differential-IK step (one QP) from ``q`` toward the
target; called once per 1/60 s waypoint it tracks a moving target.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from realissim.protocol.limits import DQ_MAX, Q_MAX, Q_MIN

from .kinematics import TIP_FRAME, base_se3, panda_model
from .kinematics import KinematicsError as IKError
from .kinematics import check_q as _check_q

# Targets keep this far inside the datasheet limits so that drive overshoot and
# the protocol's 1e-3 rad tolerance never bring a commanded q' near a hard stop.
DEFAULT_LIMIT_MARGIN = 0.05
DEFAULT_HEIGHT = 0.0125  # tip height above the table: the T's spheres have radius 12.5 mm


def down_rotation(yaw: float) -> np.ndarray:
    """Tool frame pointing straight down (z = -world z) with its x axis at ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


class PlanarIK:
    """Pink IK for the pusher tip in the plane z = ``height``, tool pointing down.

    Tasks: tip position (the plane), tool orientation (down, with a weak yaw
    term), a posture task toward ``q_rest``; limits: Franka joint limits shrunk
    by ``margin`` and joint velocities at ``speed_scale`` of the datasheet.
    """

    def __init__(self, tool_link: str = "panda_hand", tip_offset: float = 0.10,
                 height: float = DEFAULT_HEIGHT, q_rest: np.ndarray | None = None,
                 base_pos: np.ndarray | None = None, base_quat: np.ndarray | None = None,
                 margin: float = DEFAULT_LIMIT_MARGIN, speed_scale: float = 1.0,
                 tool_yaw: float | None = None, posture_cost: float = 1e-3,
                 yaw_cost: float = 0.05, solver: str = "quadprog"):
        import pink
        from pink.limits import ConfigurationLimit, VelocityLimit
        from pink.tasks import FrameTask, PostureTask

        if not 0.0 <= margin < 0.5:
            raise IKError(f"margin must lie in [0, 0.5) rad, got {margin}")
        if not 0.0 < speed_scale <= 1.0:
            raise IKError(f"speed_scale must lie in (0, 1], got {speed_scale}")
        base = None
        if base_pos is not None or base_quat is not None:
            base = base_se3(base_pos, base_quat)
        self.model = panda_model(tool_link, tip_offset, base)
        self.model.lowerPositionLimit = Q_MIN + margin
        self.model.upperPositionLimit = Q_MAX - margin
        self.model.velocityLimit = DQ_MAX * speed_scale
        self.data = self.model.createData()
        self.q_lo, self.q_hi = Q_MIN + margin, Q_MAX - margin
        self.height = float(height)
        self.solver = solver
        self.q_rest = _check_q(q_rest if q_rest is not None else
                               np.array([0.0, 0.0, 0.0, -2.2, 0.0, 2.2, 0.785]), "q_rest")
        self.tip_id = self.model.getFrameId(TIP_FRAME)
        if tool_yaw is None:
            R = self.tip_pose(np.clip(self.q_rest, self.q_lo, self.q_hi)).rotation
            tool_yaw = math.atan2(R[1, 0], R[0, 0])
        self.tool_yaw = float(tool_yaw)
        self._pink = pink
        # Orientation cost is in the tip frame: x, y (tilt) stiff, z (yaw) weak.
        self.tip_task = FrameTask(TIP_FRAME, position_cost=1.0,
                                  orientation_cost=[0.5, 0.5, yaw_cost], lm_damping=1e-6)
        self.posture = PostureTask(cost=posture_cost)
        self.posture.set_target(np.clip(self.q_rest, self.q_lo, self.q_hi))
        self.limits = [ConfigurationLimit(self.model, config_limit_gain=0.5),
                       VelocityLimit(self.model)]

    @classmethod
    def from_scene(cls, scene, height: float = DEFAULT_HEIGHT, **kw) -> PlanarIK:
        """IK for a scene's robot (``SceneDescription``): tool, tip offset, base, q_init rest."""
        rb = scene.robot
        return cls(tool_link=rb.tool.link, tip_offset=rb.tool.tip_offset,
                   height=scene.ground.z + height, q_rest=rb.q_init, base_pos=rb.base.pos,
                   base_quat=rb.base.quat, **kw)

    # ------------------------------------------------------------ kinematics
    def tip_pose(self, q: np.ndarray) -> pin.SE3:
        """World pose of the pusher tip frame for joint positions ``q``."""
        pin.framesForwardKinematics(self.model, self.data, _check_q(q))
        return self.data.oMf[self.tip_id].copy()

    def tip(self, q: np.ndarray) -> np.ndarray:
        """World position of the pusher tip for ``q``."""
        return self.tip_pose(q).translation.copy()

    def clamp(self, q: np.ndarray) -> np.ndarray:
        """``q`` moved inside the IK's (margin-shrunk) joint limits."""
        return np.clip(_check_q(q), self.q_lo + 1e-9, self.q_hi - 1e-9)

    # ------------------------------------------------------------ solving
    def step(self, q: np.ndarray, target_xy: np.ndarray, dt: float,
             height: float | None = None) -> np.ndarray:
        """One IK step of ``dt`` seconds from ``q`` toward the tip at (x, y, height)."""
        q = self.clamp(q)
        t = np.asarray(target_xy, np.float64)
        if t.shape != (2,) or not np.all(np.isfinite(t)):
            raise IKError(f"target_xy must be 2 finite numbers, got {target_xy!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise IKError(f"dt must be a positive number of seconds, got {dt}")
        z = self.height if height is None else float(height)
        if not math.isfinite(z):
            raise IKError(f"height must be finite, got {height}")
        cfg = self._pink.Configuration(self.model, self.data, q)
        self.tip_task.set_target(pin.SE3(down_rotation(self.tool_yaw), np.array([t[0], t[1], z])))
        try:
            v = self._pink.solve_ik(cfg, [self.tip_task, self.posture], dt, solver=self.solver,
                                    limits=self.limits, damping=1e-8, safety_break=False)
        except self._pink.exceptions.NoSolutionFound:
            return q  # a QP failure (never seen with these limits) holds the robot still
        return np.clip(cfg.integrate(v, dt), self.q_lo, self.q_hi)

    def solve(self, target_xyz: np.ndarray, q0: np.ndarray, iters: int = 60,
              tol: float = 2e-4, dt: float = 0.05) -> tuple[np.ndarray, float]:
        """Iterate :meth:`step` to a static solution; returns (q, tip position error in m)."""
        t = np.asarray(target_xyz, np.float64)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise IKError(f"target_xyz must be 3 finite numbers, got {target_xyz!r}")
        q = self.clamp(q0)
        err = float(np.linalg.norm(self.tip(q) - t))
        for _ in range(iters):
            q = self.step(q, t[:2], dt, height=t[2])
            err = float(np.linalg.norm(self.tip(q) - t))
            if err < tol:
                break
        return q, err

    def tilt(self, q: np.ndarray) -> float:
        """Angle in rad between the tool axis and straight down."""
        z = self.tip_pose(q).rotation[:, 2]
        return float(math.acos(max(-1.0, min(1.0, -z[2]))))
