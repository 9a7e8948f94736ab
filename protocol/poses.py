"""Poses and rotations on the wire's conventions: numpy only, quaternions (w, x, y, z).

The one home of quaternion and rotation helpers for the daemon and every client.
Functions take single values or stacks (leading axes broadcast) unless they say
otherwise. Warp kernels keep their own ``wp.func`` versions next to the kernels.
"""

from __future__ import annotations

import math

import numpy as np

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def quat_normalize(q: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Unit quaternion(s) of ``q``; raises ValueError for a zero or non-finite one.

    Scaled by the largest component first, so huge finite values (1e200) normalise
    instead of overflowing to inf/NaN.
    """
    q = np.asarray(q, np.float64)
    if not np.all(np.isfinite(q)):
        raise ValueError("quaternion has NaN or infinite components")
    big = np.max(np.abs(q), axis=-1, keepdims=True)
    if np.any(big < eps):
        raise ValueError("zero quaternion")
    s = q / big
    return s / np.linalg.norm(s, axis=-1, keepdims=True)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = np.asarray(q, np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays (spelled out: several times faster than np.cross
    on the small stacks the tick uses)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    q, v = np.asarray(q, np.float64), np.asarray(v, np.float64)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of (not necessarily unit) quaternions."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of one rotation matrix (3, 3)."""
    R = np.asarray(R, np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_from_yaw(yaw: float) -> np.ndarray:
    """Unit quaternion of a rotation by ``yaw`` rad about world z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def yaw_from_quat(q: np.ndarray) -> float:
    """Heading (rad, about z) of a quaternion: the angle of its rotated x axis in the xy plane."""
    w, x, y, z = (float(c) for c in np.asarray(q, np.float64))
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Unit quaternion of one rotation vector (axis * angle)."""
    v = np.asarray(v, np.float64)
    a = float(np.linalg.norm(v))
    if a < 1e-12:
        q = np.array([1.0, *(0.5 * v)])
        return q / np.linalg.norm(q)
    return np.array([math.cos(a / 2), *(math.sin(a / 2) * v / a)])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector of one unit quaternion, angle in [0, pi]."""
    q = np.asarray(q, np.float64)
    q = q if q[0] >= 0 else -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * math.atan2(s, q[0]) * q[1:] / s


def quat_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of the rotation between unit quaternions ``a`` and ``b``."""
    d = abs(float(np.dot(np.asarray(a, np.float64), np.asarray(b, np.float64))))
    return 2.0 * math.acos(min(1.0, d))


def pose_matrix(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform of one pose."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(quat)
    T[:3, 3] = pos
    return T


__all__ = ["IDENTITY", "cross", "matrix_to_quat", "pose_matrix", "quat_angle", "quat_conj",
           "quat_from_yaw", "quat_mul", "quat_normalize", "quat_rotate", "quat_to_matrix",
           "quat_to_rotvec", "rotvec_to_quat", "yaw_from_quat"]
