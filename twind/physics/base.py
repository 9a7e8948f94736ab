"""The physics interface shared by every backend, and the arrays it reads and writes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

# The part of MuJoCo's state that, with the model, determines every later step
# exactly (MuJoCo's integration state less what the tick rewrites or never uses:
# applied forces are set every tick, no mocap bodies, equality or plugins here).
# Both backends read and write this same layout, so states move between them.
EXACT_STATE = int(mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS
                  | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_ACT
                  | mujoco.mjtState.mjSTATE_WARMSTART | mujoco.mjtState.mjSTATE_CTRL)


@dataclass
class TwinState:
    """Everything the tick advances, batched over N worlds (plain arrays).

    Quaternions are (w, x, y, z); velocities and poses are in the world frame;
    ``angvel`` is the world-frame angular velocity.
    """

    time: np.ndarray  # (N,)
    q: np.ndarray  # (N, 7)
    qd: np.ndarray  # (N, 7)
    body_pos: np.ndarray  # (N, B, 3)
    body_quat: np.ndarray  # (N, B, 4)
    body_linvel: np.ndarray  # (N, B, 3) velocity of the body's centre of mass
    body_angvel: np.ndarray  # (N, B, 3)

    def world(self, i: int) -> TwinState:
        """The state of world ``i`` as a batch of one (copies)."""
        return TwinState(*(np.array(getattr(self, f)[i : i + 1])
                           for f in self.__dataclass_fields__))


class Physics(Protocol):
    """A physics backend: N worlds of one scene advanced one tick at a time."""

    nworld: int
    nbody: int

    def step(self, q_des: np.ndarray, wrench: np.ndarray | None = None) -> None:
        """Advance every world one tick (``substeps`` steps) toward ``q_des`` (N, 7).

        ``wrench`` (N, B, 6) is force and torque per free body, world frame, at
        the body's centre of mass; it is held for the whole tick.
        """

    def times(self) -> np.ndarray:
        """Sim time of every world (N,)."""

    def state(self) -> TwinState:
        """A copy of the current state of every world."""

    def set_state(self, world: int, q: np.ndarray | None = None,
                  body_pos: np.ndarray | None = None, body_quat: np.ndarray | None = None
                  ) -> None:
        """Teleport world ``world``: robot joints and/or body poses; velocities become zero."""

    def link_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World poses of every model body: positions (N, nbody_model, 3), quats (N, ., 4)."""

    def get_exact(self) -> np.ndarray:
        """(N, S) float64 exact state of every world, in the ``EXACT_STATE`` layout."""

    def set_exact(self, worlds, rows: np.ndarray) -> None:
        """Write exact state rows into ``worlds``; stepping continues from there."""

    def snapshot(self) -> Snapshot:
        """Every world's state now, to be read while later ticks are computed (see Snapshot)."""


class Snapshot(Protocol):
    """The state of every world at one tick, readable after the next tick was launched.

    A backend that steps asynchronously (mujoco-warp on CUDA: ``copies`` is True) copies
    the state in stream order, so the host can read tick t while the device computes
    t + 1; one that steps synchronously reads its live state and refuses once it changed.
    A backend keeps the last two snapshots: reading an older one is refused.
    """

    copies: bool

    def state(self) -> TwinState:
        """The state of every world at the snapshot."""

    def link_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World poses of every model body at the snapshot."""

    def exact(self) -> np.ndarray:
        """(N, S) float64 exact state rows at the snapshot (``EXACT_STATE`` layout)."""


class LiveSnapshot:
    """The snapshot of a synchronous backend: its live state, refused once it changed."""

    copies = False

    def __init__(self, physics, changes: int):
        self._physics, self._changes = physics, changes

    def _check(self):
        if self._physics.changes != self._changes:
            raise RuntimeError("snapshot read after its worlds changed (this backend steps "
                               "synchronously: read a snapshot before the next step)")
        return self._physics

    def state(self) -> TwinState:
        """The state of every world at the snapshot."""
        return self._check().state()

    def link_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World poses of every model body at the snapshot."""
        return self._check().link_poses()

    def exact(self) -> np.ndarray:
        """(N, S) float64 exact state rows at the snapshot."""
        return self._check().get_exact()
