"""The one Panda kinematics: Pinocchio on example-robot-data's URDF plus the scene's tool and base.

The twin's MuJoCo model is built from the same URDF, so forward kinematics here
agree with the twin's link poses (a test checks it). Used by the planar IK, the
scripted expert, the dashboard's link poses and scripted pushes in tests.
``scene`` arguments only need ``robot.tool.link``, ``robot.tool.tip_offset`` and
``robot.base.pos/quat``: a ``SceneDescription`` (or the daemon's own scene).
"""

from __future__ import annotations

import os
from functools import lru_cache
from typing import Any

import numpy as np
import pinocchio as pin

from realissim.protocol.limits import JOINT_NAMES, Q_MAX, Q_MIN

TIP_FRAME = "pusher_tip"
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
LINKS = tuple(f"panda_link{i}" for i in range(8)) + ("panda_hand",)


class KinematicsError(ValueError):
    """A tool link, joint vector or target the kinematics cannot work with."""


def check_q(q: Any, name: str = "q") -> np.ndarray:
    """``q`` as 7 finite float64 values, else KinematicsError naming the problem."""
    a = np.asarray(q, np.float64)
    if a.shape != (len(JOINT_NAMES),):
        raise KinematicsError(f"{name} must have shape (7,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise KinematicsError(f"{name} contains NaN or Inf")
    return a


@lru_cache(maxsize=1)
def _robot() -> Any:
    import example_robot_data

    return example_robot_data.load("panda")


@lru_cache(maxsize=1)
def _full_model() -> pin.Model:
    """example-robot-data's Panda; without that package, the URDF ``REALISSIM_PANDA_URDF``
    names (the twin's, e.g. its panda_collision.urdf: the same joints and frames)."""
    try:
        return _robot().model
    except ImportError:
        path = os.environ.get("REALISSIM_PANDA_URDF")
        if not path:
            raise
        return pin.buildModelFromUrdf(path)


@lru_cache(maxsize=1)
def _arm_model() -> pin.Model:
    full = _full_model()
    lock = [full.getJointId(n) for n in FINGER_JOINTS if full.existJointName(n)]
    return pin.buildReducedModel(full, lock, pin.neutral(full))


def base_se3(pos: Any = None, quat: Any = None) -> pin.SE3:
    """The robot base pose (position, quaternion w x y z) as an SE3."""
    p = np.zeros(3) if pos is None else np.asarray(pos, np.float64)
    q = np.array([1.0, 0, 0, 0]) if quat is None else np.asarray(quat, np.float64)
    return pin.SE3(pin.Quaternion(q[0], q[1], q[2], q[3]).normalized().toRotationMatrix(), p)


def panda_model(tool_link: str = "panda_hand", tip_offset: float = 0.10,
                base: pin.SE3 | None = None) -> pin.Model:
    """Pinocchio model of the 7-joint arm with a ``pusher_tip`` frame, placed at ``base``."""
    model = pin.Model(_arm_model())  # a copy: frames and placements are changed below
    names = tuple(model.names[i] for i in range(1, model.njoints))
    if names != JOINT_NAMES:
        raise KinematicsError(f"unexpected Panda joints {names}; expected {JOINT_NAMES}")
    if not model.existFrame(tool_link):
        raise KinematicsError(f"robot.tool.link {tool_link!r} is not a frame of the Panda model")
    if base is not None:
        # everything hangs off the universe joint: move its child joint and its frames
        model.jointPlacements[1] = base * model.jointPlacements[1]
        for i in range(1, model.nframes):
            fr = model.frames[i]
            if fr.parentJoint == 0:
                fr.placement = base * fr.placement
                model.frames[i] = fr
    link = model.getFrameId(tool_link)
    f = model.frames[link]
    placement = f.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, float(tip_offset)]))
    model.addFrame(pin.Frame(TIP_FRAME, f.parentJoint, link, placement, pin.FrameType.OP_FRAME))
    return model


def _xyzw(R: np.ndarray) -> np.ndarray:
    q = pin.Quaternion(R)
    return np.array([q.x, q.y, q.z, q.w])


def link_meshes() -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """(link, STL path, position, quaternion x y z w) of each collision mesh in its link frame."""
    robot = _robot()
    model = robot.model
    out = []
    for g in robot.collision_model.geometryObjects:
        link = model.frames[g.parentFrame].name
        path = str(g.meshPath)
        if link not in LINKS or not path.lower().endswith(".stl"):
            continue
        M = model.frames[g.parentFrame].placement.inverse() * g.placement
        out.append((link, path, np.array(M.translation), _xyzw(M.rotation)))
    return out


class PandaKinematics:
    """Forward kinematics of links and pusher tip, and a small IK holding the tool vertical."""

    def __init__(self, tool_link: str = "panda_hand", tip_offset: float = 0.10,
                 base_pos: Any = None, base_quat: Any = None):
        base = None if base_pos is None and base_quat is None else base_se3(base_pos, base_quat)
        self.model = panda_model(tool_link, tip_offset, base)
        self.data = self.model.createData()
        self.tool_link = tool_link
        self.tip_offset = float(tip_offset)
        self.tip_id = self.model.getFrameId(TIP_FRAME)
        self.link_ids = {n: self.model.getFrameId(n) for n in LINKS}

    @classmethod
    def from_scene(cls, scene: Any) -> PandaKinematics:
        """Kinematics of a scene's robot (its tool link, tip offset and base pose), world frame."""
        rb = scene.robot
        return cls(rb.tool.link, rb.tool.tip_offset, rb.base.pos, rb.base.quat)

    def _fk(self, q: Any) -> None:
        pin.framesForwardKinematics(self.model, self.data, check_q(q))

    def link_poses(self, q: Any) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """(position, rotation matrix) of every link of :data:`LINKS` for joint positions q."""
        self._fk(q)
        return {n: (self.data.oMf[i].translation.copy(), self.data.oMf[i].rotation.copy())
                for n, i in self.link_ids.items()}

    def tip_pose(self, q: Any) -> pin.SE3:
        """Pose of the pusher tip frame for ``q``."""
        self._fk(q)
        return self.data.oMf[self.tip_id].copy()

    def tip(self, q: Any) -> np.ndarray:
        """Position of the pusher tip for ``q``."""
        return self.tip_pose(q).translation.copy()

    def solve(self, target: Any, q0: Any, iters: int = 200, tol: float = 1e-4,
              null_gain: float = 0.05) -> tuple[np.ndarray, float]:
        """Joint positions putting the tip at ``target`` with the tool pointing straight down.

        Damped least squares, clamped to the joint limits each iteration, with a
        null-space pull toward ``q0`` (keeps the elbow where it was). Returns
        (q, residual position error in m).
        """
        target = np.asarray(target, np.float64)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise KinematicsError(f"target must be 3 finite numbers, got {target!r}")
        seed = check_q(q0, "q0")
        q = np.clip(seed.copy(), Q_MIN, Q_MAX)
        err = np.inf
        down = np.array([0.0, 0.0, -1.0])
        for _ in range(iters):
            M = self.tip_pose(q)
            e_pos = target - M.translation
            e_rot = np.cross(M.rotation[:, 2], down)
            err = float(np.linalg.norm(e_pos))
            if err < tol and np.linalg.norm(e_rot) < 1e-3:
                break
            J = pin.computeFrameJacobian(self.model, self.data, q, self.tip_id,
                                         pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            e = np.concatenate([e_pos, e_rot])
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), e)
            N = np.eye(len(q)) - np.linalg.pinv(J) @ J
            dq += null_gain * N @ (seed - q)
            q = np.clip(q + dq, Q_MIN, Q_MAX)
        return q, err

    def solve_path(self, tips: Any, q0: Any, tol: float = 1e-3) -> np.ndarray:
        """Joint positions (N, 7) for tip positions (N, 3), each solve seeded by the last."""
        out, q = [], check_q(q0, "q0")
        for p in np.asarray(tips, np.float64):
            q, err = self.solve(p, q)
            if err > tol:
                raise KinematicsError(f"tip position {p.round(4).tolist()} is not reachable "
                                      f"(residual {err * 1e3:.1f} mm)")
            out.append(q)
        return np.array(out)


def polyline(points: Any, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along a polyline through ``points``."""
    p = np.asarray(points, np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, p[:, k]) for k in range(p.shape[1])], axis=1)
