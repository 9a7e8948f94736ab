"""MuJoCo (C, CPU) backend: one MjData per world, stepped in a loop."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

from realissim.protocol.poses import cross, quat_rotate

from ..scene import Scene
from .base import EXACT_STATE, LiveSnapshot, TwinState
from .model import ModelIndex, build_model


class MujocoPhysics:
    """N worlds of one scene on the CPU with MuJoCo's C engine."""

    name = "mujoco"

    # below this many worlds per thread a thread pool costs more than it saves
    WORLDS_PER_THREAD = 4

    def __init__(self, scene: Scene, nworld: int = 1,
                 built: tuple[mujoco.MjModel, ModelIndex] | None = None,
                 threads: int | None = None):
        self.scene = scene
        self.model, self.idx = built or build_model(scene)
        self.nworld = nworld
        self.nbody = len(scene.bodies)
        self.substeps = scene.physics.substeps
        self.datas = [mujoco.MjData(self.model) for _ in range(nworld)]
        if threads is None:
            threads = min(os.cpu_count() or 1, nworld // self.WORLDS_PER_THREAD)
        self.threads = max(1, int(threads))
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        bounds = np.linspace(0, nworld, self.threads + 1).astype(int)
        self._ranges = [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        # the tick reads the state twice (the correction, then the published state):
        # it is computed once per change; step/set_state/reset invalidate it
        self._state: TwinState | None = None
        self._links: tuple[np.ndarray, np.ndarray] | None = None
        self.changes = 0  # counts writes to the worlds (LiveSnapshot refuses stale reads)
        self._ipos = self.model.body_ipos[self.idx.body_ids].copy()  # COM in the body frame
        for w in range(nworld):
            self.reset(w)
        self._warned = self._warning_counts()

    _BAD = [int(mujoco.mjtWarning.mjWARN_BADQACC), int(mujoco.mjtWarning.mjWARN_BADQPOS),
            int(mujoco.mjtWarning.mjWARN_BADQVEL)]

    def _warning_counts(self) -> np.ndarray:
        return np.array([int(d.warning.number[self._BAD].sum()) for d in self.datas])

    def unstable(self) -> np.ndarray:
        """(N,) bool: worlds MuJoCo found unstable (and reset to its defaults) since last asked."""
        counts = self._warning_counts()
        out = counts != self._warned
        self._warned = counts
        return out

    def _changed(self) -> None:
        """Every write to the worlds: drop the cached reads, date live snapshots."""
        self._state = self._links = None
        self.changes += 1

    def reset(self, world: int) -> None:
        """Put world ``world`` back at the scene's initial robot q and body poses."""
        self._changed()
        d = self.datas[world]
        mujoco.mj_resetData(self.model, d)
        q0 = self.scene.robot.q_init
        d.qpos[self.idx.arm_qpos] = q0
        d.ctrl[:] = q0
        for b, adr in zip(self.scene.bodies, self.idx.body_qpos):
            d.qpos[adr : adr + 3] = b.init.pos
            d.qpos[adr + 3 : adr + 7] = b.init.quat
        mujoco.mj_forward(self.model, d)

    def step(self, q_des: np.ndarray, wrench: np.ndarray | None = None) -> None:
        """Advance every world one tick toward ``q_des`` with ``wrench`` on the free bodies."""
        q_des = np.broadcast_to(np.asarray(q_des, np.float64), (self.nworld, 7))
        self._changed()
        ids = self.idx.body_ids
        for w, d in enumerate(self.datas):
            d.ctrl[:] = q_des[w]
            d.xfrc_applied[:] = 0.0
            if wrench is not None:
                d.xfrc_applied[ids] = wrench[w]
        if self._pool is None:
            for d in self.datas:
                self._advance(d)
        else:
            # worlds are independent and mj_step releases the GIL: the same steps, in parallel
            list(self._pool.map(self._advance_range, self._ranges))

    def _advance(self, d: mujoco.MjData) -> None:
        # one call for the tick's substeps (the same C loop as one call each, bit for bit):
        # a pool thread takes the GIL back twice a world instead of substeps + 1 times
        mujoco.mj_step(self.model, d, self.substeps)
        mujoco.mj_kinematics(self.model, d)  # link poses of the state after the step

    def _advance_range(self, r: range) -> None:
        for w in r:
            self._advance(self.datas[w])

    def close(self) -> None:
        """Stop the worker threads (stepping continues on the calling thread)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __del__(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    def times(self) -> np.ndarray:
        """Sim time of every world (N,)."""
        return np.array([d.time for d in self.datas])

    def state(self) -> TwinState:
        """A copy of the state of every world (shared until the next change: read only)."""
        if self._state is None:
            self._state = self._read_state()
        return self._state

    def _read_state(self) -> TwinState:
        n, b = self.nworld, self.nbody
        idx = self.idx
        qpos = np.stack([d.qpos for d in self.datas])
        qvel = np.stack([d.qvel for d in self.datas])
        pa = idx.body_qpos[:, None] + np.arange(7)
        va = idx.body_qvel[:, None] + np.arange(6)
        pose, vel = qpos[:, pa], qvel[:, va]  # (N, B, 7), (N, B, 6)
        quat = pose[..., 3:]
        # free-joint qvel: origin velocity in the world frame, angular velocity in the
        # body frame; report the centre of mass velocity and world angular velocity
        w = quat_rotate(quat, vel[..., 3:])
        r = quat_rotate(quat, np.broadcast_to(self._ipos, (n, b, 3)))
        return TwinState(np.array([d.time for d in self.datas]), qpos[:, idx.arm_qpos],
                         qvel[:, idx.arm_qvel], pose[..., :3].copy(), quat.copy(),
                         vel[..., :3] + cross(w, r), w)

    def set_state(self, world: int, q: np.ndarray | None = None,
                  body_pos: np.ndarray | None = None, body_quat: np.ndarray | None = None
                  ) -> None:
        """Teleport one world; all velocities are zeroed and q' follows q."""
        self._changed()
        d = self.datas[world]
        if q is not None:
            d.qpos[self.idx.arm_qpos] = q
            d.ctrl[:] = q
        for k, adr in enumerate(self.idx.body_qpos):
            if body_pos is not None:
                d.qpos[adr : adr + 3] = body_pos[k]
            if body_quat is not None:
                d.qpos[adr + 3 : adr + 7] = body_quat[k] / np.linalg.norm(body_quat[k])
        d.qvel[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, d)

    def link_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions and quaternions of every model body, per world (read only)."""
        if self._links is None:
            self._links = (np.stack([d.xpos.copy() for d in self.datas]),
                           np.stack([d.xquat.copy() for d in self.datas]))
        return self._links

    def snapshot(self) -> LiveSnapshot:
        """The worlds now, readable until the next change (this engine steps synchronously)."""
        return LiveSnapshot(self, self.changes)

    # ------------------------------------------------------------ exact state
    def exact_size(self) -> int:
        """Length of one world's exact state vector (see ``base.EXACT_STATE``)."""
        return int(mujoco.mj_stateSize(self.model, EXACT_STATE))

    def get_exact(self) -> np.ndarray:
        """(N, S) float64: everything MuJoCo needs to continue each world exactly."""
        out = np.empty((self.nworld, self.exact_size()))
        for w, d in enumerate(self.datas):
            mujoco.mj_getState(self.model, d, out[w], EXACT_STATE)
        return out

    def set_exact(self, worlds, rows: np.ndarray) -> None:
        """Write exact state rows (len(worlds), S) into ``worlds`` (continues bit for bit)."""
        self._changed()
        rows = np.atleast_2d(np.asarray(rows, np.float64))
        for w, row in zip(np.atleast_1d(worlds), rows):
            d = self.datas[int(w)]
            mujoco.mj_setState(self.model, d, np.ascontiguousarray(row), EXACT_STATE)
            d.xfrc_applied[:] = 0.0
            # derived quantities (link poses) of the restored state; mj_step recomputes all
            # of them from the integration state, so this does not change what follows
            mujoco.mj_kinematics(self.model, d)
