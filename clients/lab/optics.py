"""Pinhole camera maths of the lab: OpenCV calibration to MuJoCo/OpenGL cameras and back.

Conventions: ``K`` is OpenCV's 3x3 intrinsic matrix with pixel *centres* at
integer coordinates (the top-left pixel's centre is (0, 0), so the image spans
[-0.5, W - 0.5] in u). ``T_world_cam`` is camera-to-world with OpenCV camera
axes: x right, y down, z forward. MuJoCo cameras look along their -z axis with
y up, and OpenGL pixels span [i, i + 1].
"""

from __future__ import annotations

import math

import numpy as np

from realissim.protocol.poses import matrix_to_quat

# OpenCV camera axes (x right, y down, z forward) -> MuJoCo's (x right, y up, -z forward)
CV_TO_MJ = np.diag([1.0, -1.0, -1.0])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    fwd = target - eye
    if np.linalg.norm(fwd) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: 'up' is parallel to the viewing direction")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, fwd, eye
    return T


def intrinsics_from_fovy(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """K of a square-pixel camera with vertical field of view ``fovy_deg``, centred."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the same lens on an image resampled by (sx, sy), keeping pixel-centre convention."""
    K2 = np.array(K, np.float64, copy=True)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 1] *= sx
    # a pixel edge stays a pixel edge: (u + 0.5) scales, not u
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def project(K: np.ndarray, T_world_cam: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) of world points (..., 3) by the pinhole model."""
    p = np.asarray(points, np.float64)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    pc = (p - t) @ R  # world -> camera: R^T (p - t), row-vector form
    if np.any(pc[..., 2] <= 0):
        raise ValueError("project: a point is behind the camera")
    uvw = pc @ np.asarray(K, np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def mujoco_camera_quat(T_world_cam: np.ndarray) -> np.ndarray:
    """Orientation (w, x, y, z) of a MuJoCo camera equal to an OpenCV camera pose."""
    R = np.asarray(T_world_cam, np.float64)[:3, :3] @ CV_TO_MJ
    return matrix_to_quat(R)


def gl_frustum(K: np.ndarray, width: int, height: int, near: float
               ) -> tuple[float, float, float, float]:
    """MuJoCo frustum (center, half-width, bottom, top) at ``near`` reproducing ``K`` exactly.

    Image edges are at u = -0.5 and u = W - 0.5 in OpenCV pixel coordinates; the
    camera's y axis points up in OpenGL, so OpenCV rows above cy are positive.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(K[0, 1]) > 1e-9:
        raise ValueError("gl_frustum: skewed intrinsics (K[0,1] != 0) cannot be rendered")
    left = near * (-0.5 - cx) / fx
    right = near * (width - 0.5 - cx) / fx
    top = near * (cy + 0.5) / fy
    bottom = -near * (height - 0.5 - cy) / fy
    return (left + right) / 2, (right - left) / 2, bottom, top
