"""Physics backends (MuJoCo on CPU, mujoco-warp on GPU) behind one interface."""

from __future__ import annotations

from ..scene import Scene
from .base import Physics, Snapshot, TwinState

BACKENDS = ("mujoco", "mujoco-warp")

__all__ = ["BACKENDS", "Physics", "Snapshot", "TwinState", "make_physics"]


def make_physics(scene: Scene, backend: str = "mujoco", nworld: int = 1,
                 device: str = "cpu", built=None) -> Physics:
    """Build a physics backend by name for ``nworld`` worlds of ``scene``.

    ``built``: the ``(MjModel, ModelIndex)`` of ``build_model(scene)`` when already made.
    """
    if backend == "mujoco":
        from .mujoco_backend import MujocoPhysics

        return MujocoPhysics(scene, nworld, built=built)
    if backend == "mujoco-warp":
        from .warp_backend import WarpPhysics

        return WarpPhysics(scene, nworld, device=device, built=built)
    raise ValueError(f"unknown physics backend {backend!r}; choose one of {list(BACKENDS)}")
