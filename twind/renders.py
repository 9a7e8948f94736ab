"""Virtual cameras: the twin's renders of its own state, published on ``render/<cam>``."""

from __future__ import annotations

import numpy as np

from .render.gaussians import GaussianDensity, build_scene_gaussians
from .scene import CameraConfig, Scene
from .views import SceneRenderer


class VirtualCameras:
    """One renderer per virtual camera (static or attached to a robot link), each at its rate."""

    def __init__(self, scene: Scene, model, idx, device: str = "cpu",
                 density: GaussianDensity | None = None, rate_scale: float = 1.0):
        self.tick_rate = scene.physics.rate
        cams = [c for c in scene.cameras if not c.real and c.rate > 0]
        g = build_scene_gaussians(scene, model, idx, density) if cams else None
        self.cams: list[tuple[CameraConfig, SceneRenderer, int, int]] = []
        for k, c in enumerate(cams):
            every = max(1, round(self.tick_rate / (c.rate * rate_scale)))
            # cameras of one rate take turns (a phase each), so one tick renders one of them
            self.cams.append((c, SceneRenderer(scene, model, idx, [c], device, gaussians=g),
                              every, k % every))

    def due(self, seq: int) -> list[str]:
        """Names of the cameras to render at tick ``seq``."""
        return [c.name for c, _, every, phase in self.cams if seq % every == phase]

    def render(self, name: str, link_pos: np.ndarray, link_quat: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 image of camera ``name`` for the given link poses."""
        for c, r, _, _ in self.cams:
            if c.name == name:
                return r.render(link_pos, link_quat)[0]
        raise KeyError(name)
