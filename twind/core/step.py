"""One tick of N worlds: ``step(model, state, control)``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..trajectory import TrajectoryPoints
from .model import TwinModel
from .state import TwinState


@dataclass
class Control:
    """What acts on the worlds during one tick.

    ``q_des`` (N, 7) overrides the drive targets; by default each world's
    trajectory gives them (its value at the tick's start). ``wrench`` (N, B, 6)
    is force and torque on each free body, world frame at its centre of mass,
    held for the whole tick (visual forces, external pushes).
    """

    q_des: np.ndarray | None = None
    wrench: np.ndarray | None = None


def step(model: TwinModel, state: TwinState, control: Control | None = None) -> TrajectoryPoints:
    """Advance every world of ``state`` one tick in place; returns the q' each world used."""
    control = control or Control()
    if state.model is not model and state.model.scene.hash != model.scene.hash:
        raise ValueError("state belongs to another scene's model")
    pts = state.traj.at(state.times())
    if control.q_des is not None:
        q_des = np.broadcast_to(np.asarray(control.q_des, np.float64), pts.q_des.shape)
        pts = TrajectoryPoints(q_des.copy(), pts.index, pts.progress, pts.done)
    state.physics.step(pts.q_des, control.wrench)
    state.seq += 1
    return pts
