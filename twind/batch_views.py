"""One virtual camera rendered in N worlds with one rasterizer call (evaluation, demo renders).

The same Gaussians, poser and rasterizer as the daemon's virtual cameras
(``views.SceneRenderer``): the scene's Gaussians are posed in every world at once and
the rasterizer's multi-world mode gives each world's camera its own world's Gaussians.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .render.gaussians import GaussianPoser, SceneGaussians, build_scene_gaussians
from .render.rasterizer import Rasterizer
from .scene import CameraConfig, Scene
from .views import _to_uint8, pose_matrix, raster_intrinsics


def find_camera(scene: Scene, name: str) -> CameraConfig:
    """The scene's camera ``name`` (real or virtual), or a clear error."""
    for c in scene.cameras:
        if c.name == name:
            return c
    raise ValueError(f"scene {scene.name!r} has no camera {name!r} "
                     f"(cameras: {[c.name for c in scene.cameras]})")


class BatchCameraRenderer:
    """(N, H, W, 3) uint8 images of camera ``cam`` in N worlds from their link poses."""

    def __init__(self, scene: Scene, mjm, idx, cam: CameraConfig, nworld: int,
                 device: str = "cpu", gaussians: SceneGaussians | None = None):
        if nworld < 1:
            raise ValueError(f"nworld must be >= 1, got {nworld}")
        self.cam, self.nworld = cam, int(nworld)
        self.W, self.H = cam.width, cam.height
        self.device = wp.get_device(device)
        g = gaussians or build_scene_gaussians(scene, mjm, idx)
        self.poser = GaussianPoser(g, self.nworld, self.device)
        self.r = Rasterizer(len(g) * self.nworld, self.nworld, self.W, self.H,
                            device=self.device, world_offsets=self.poser.world_offsets,
                            cam_world=np.arange(self.nworld))
        self.r.set_background(np.ones(3) * 0.9)  # as the daemon's virtual cameras
        self.out = wp.zeros(self.nworld * self.W * self.H * 3, dtype=wp.uint8,
                            device=self.device)
        self.link = -1
        if cam.attach:
            names = [mjm.body(i).name for i in range(mjm.nbody)]
            if cam.attach not in names:
                raise ValueError(f"camera {cam.name!r} is attached to unknown link "
                                 f"{cam.attach!r}")
            self.link = names.index(cam.attach)
        self.K = raster_intrinsics(np.repeat(np.asarray(cam.K)[None], self.nworld, 0))

    def camera_poses(self, link_pos: np.ndarray, link_quat: np.ndarray) -> np.ndarray:
        """(N, 4, 4) camera-to-world of every world (an attached camera follows its link)."""
        if self.link < 0:
            return np.repeat(np.asarray(self.cam.T)[None], self.nworld, 0)
        return np.stack([pose_matrix(link_pos[w, self.link], link_quat[w, self.link]) @ self.cam.T
                         for w in range(self.nworld)])

    def render(self, link_pos: np.ndarray, link_quat: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 for link poses (N, nlink, 3) / (N, nlink, 4) of N worlds."""
        link_pos, link_quat = np.asarray(link_pos), np.asarray(link_quat)
        if link_pos.shape[0] != self.nworld or link_quat.shape[0] != self.nworld:
            raise ValueError(f"need link poses of {self.nworld} worlds, got {link_pos.shape}")
        p = self.poser
        means, quats = p.update(link_pos, link_quat)
        self.r.set_cameras(np.linalg.inv(self.camera_poses(link_pos, link_quat)), self.K)
        rgb, _, _ = self.r.forward(means, quats, p.scales, p.opacities, p.colors)
        wp.launch(_to_uint8, dim=rgb.size, inputs=[rgb.flatten()], outputs=[self.out],
                  device=self.device)
        return self.out.numpy().reshape(self.nworld, self.H, self.W, 3)
