"""Whole-scene renders from the scene's cameras (virtual views, and test frames)."""

from __future__ import annotations

import numpy as np
import warp as wp

from .render.gaussians import (
    GaussianDensity,
    GaussianPoser,
    SceneGaussians,
    build_scene_gaussians,
)
from .render.rasterizer import Rasterizer
from .scene import CameraConfig, Scene


@wp.kernel(enable_backward=False)
def _to_uint8(rgb: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.uint8)):
    i = wp.tid()
    c = rgb[i]
    for k in range(3):
        out[3 * i + k] = wp.uint8(int(wp.clamp(c[k], 0.0, 1.0) * 255.0 + 0.5))


def raster_intrinsics(K: np.ndarray) -> np.ndarray:
    """OpenCV intrinsics (pixel centres at integer coordinates, as calibration tools and
    the lab use) converted to the rasterizer's convention (centres at +0.5)."""
    K = np.array(K, dtype=np.float64)
    K[..., 0, 2] += 0.5
    K[..., 1, 2] += 0.5
    return K


def pose_matrix(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """4x4 transform of a position and (w, x, y, z) quaternion."""
    w, x, y, z = quat / np.linalg.norm(quat)
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = pos
    return T


class SceneRenderer:
    """Renders every Gaussian of the scene from a group of same-sized cameras."""

    def __init__(self, scene: Scene, model, idx, cams: list[CameraConfig], device: str = "cpu",
                 gaussians: SceneGaussians | None = None,
                 density: GaussianDensity | None = None):
        if not cams or len({(c.width, c.height) for c in cams}) != 1:
            raise ValueError("SceneRenderer needs cameras of one image size")
        self.cams, self.model = cams, model
        self.W, self.H = cams[0].width, cams[0].height
        self.g = gaussians or build_scene_gaussians(scene, model, idx, density)
        self.device = wp.get_device(device)
        d = self.device
        g = self.g
        self.r = Rasterizer(len(g), len(cams), self.W, self.H, device=d)
        self.r.set_background(np.ones(3) * 0.9)
        # posed on the device and converted to bytes there: a render reads back 1 byte a
        # channel and costs the tick no per-Gaussian host work
        self.poser = GaussianPoser(g, 1, d)
        self.out = wp.zeros(len(cams) * self.W * self.H * 3, dtype=wp.uint8, device=d)
        self.link_ids = {model.body(i).name: i for i in range(model.nbody)}

    def camera_poses(self, link_pos: np.ndarray, link_quat: np.ndarray) -> np.ndarray:
        """Camera-to-world transforms now (attached cameras follow their link)."""
        out = []
        for c in self.cams:
            if c.attach:
                b = self.link_ids[c.attach]
                out.append(pose_matrix(link_pos[b], link_quat[b]) @ c.T)
            else:
                out.append(c.T)
        return np.stack(out)

    def render(self, link_pos: np.ndarray, link_quat: np.ndarray) -> np.ndarray:
        """(C, H, W, 3) uint8 images of the scene with bodies at the given poses."""
        p = self.poser
        means, quats = p.update(link_pos[None], link_quat[None])
        self.r.set_cameras(np.linalg.inv(self.camera_poses(link_pos, link_quat)),
                           raster_intrinsics(np.stack([c.K for c in self.cams])))
        rgb, _, _ = self.r.forward(means, quats, p.scales, p.opacities, p.colors)
        wp.launch(_to_uint8, dim=rgb.size, inputs=[rgb.flatten()], outputs=[self.out],
                  device=self.device)
        return self.out.numpy().reshape(len(self.cams), self.H, self.W, 3)
