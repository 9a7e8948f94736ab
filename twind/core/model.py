"""The static half of the twin: a model built once from the scene, shared by every world."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..physics import BACKENDS
from ..physics.model import ModelIndex, build_model
from ..scene import Scene


@dataclass(frozen=True, eq=False)
class TwinModel:
    """Everything about a twin that does not change while it runs.

    One ``TwinModel`` serves one world (the online daemon) or thousands (offline
    evaluation); ``make_state`` gives it worlds to advance.
    """

    scene: Scene
    backend: str  # physics backend of the states made from it: "mujoco" or "mujoco-warp"
    device: str  # warp device of that backend ("cpu" for the C engine)
    mjm: mujoco.MjModel
    idx: ModelIndex
    body_names: tuple[str, ...]
    tip: np.ndarray  # pusher tip in the tool link's frame
    dt: float  # one tick: substeps x timestep

    @property
    def nbody(self) -> int:
        """Number of free bodies (the ones in ``State.bodies``)."""
        return len(self.body_names)

    @property
    def nlink(self) -> int:
        """Number of model bodies (rows of the link poses)."""
        return int(self.mjm.nbody)

    def body_index(self, name: str) -> int:
        """Index of free body ``name`` (KeyError naming the known bodies)."""
        try:
            return self.body_names.index(name)
        except ValueError:
            raise KeyError(f"unknown body {name!r} "
                           f"(scene bodies: {list(self.body_names)})") from None


def build(scene: Scene, backend: str = "mujoco", device: str = "cpu") -> TwinModel:
    """Compile ``scene`` once into a model for ``backend`` on ``device``."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown physics backend {backend!r}; choose one of {list(BACKENDS)}")
    mjm, idx = build_model(scene)
    dt = scene.physics.substeps * float(mjm.opt.timestep)
    return TwinModel(scene, backend, device if backend == "mujoco-warp" else "cpu", mjm, idx,
                     tuple(b.name for b in scene.bodies),
                     np.array([0.0, 0.0, scene.robot.tool.tip_offset]), dt)
