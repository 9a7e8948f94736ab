"""The changing half of the twin: N worlds' state, saved, loaded and forked world by world.

A ``TwinState`` is everything needed to continue each world exactly: the physics
state in MuJoCo's integration layout (time, joint positions and velocities of
robot and bodies, actuator targets, the solver's warm start), the trajectory
each world follows and its progress, and the tick counter. The visual
correction's estimate is not part of it: it is rebuilt from the next camera
frames, as after a reset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from realissim.protocol.poses import quat_rotate

from ..physics import Physics, Snapshot, make_physics
from ..trajectory import TrajectoryBatch
from .model import TwinModel

FORMAT = "realissim-state"
FORMAT_VERSION = 1


class StateFileError(ValueError):
    """A saved state that cannot be loaded into this model (other scene, shape or format)."""


@dataclass
class Observation:
    """What every world looks like after a tick (plain arrays over worlds, world frame)."""

    time: np.ndarray  # (N,)
    q: np.ndarray  # (N, 7)
    qd: np.ndarray  # (N, 7)
    body_pos: np.ndarray  # (N, B, 3) body origin
    body_quat: np.ndarray  # (N, B, 4) (w, x, y, z)
    body_linvel: np.ndarray  # (N, B, 3) of the centre of mass
    body_angvel: np.ndarray  # (N, B, 3)
    link_pos: np.ndarray  # (N, nlink, 3) every model body
    link_quat: np.ndarray  # (N, nlink, 4)
    ee_pos: np.ndarray  # (N, 3) pusher tip


class TwinState:
    """N worlds of one model: physics data, trajectories, tick counters."""

    def __init__(self, model: TwinModel, physics: Physics, traj: TrajectoryBatch,
                 seq: np.ndarray):
        self.model = model
        self.physics = physics
        self.traj = traj
        self.seq = seq

    @property
    def nworld(self) -> int:
        return self.physics.nworld

    def times(self) -> np.ndarray:
        """Sim time of every world (N,)."""
        return self.physics.times()

    def observe(self, snapshot: Snapshot | None = None) -> Observation:
        """The observation of every world now, or at ``snapshot`` (a ``physics.snapshot()``)."""
        src = snapshot or self.physics
        st = src.state()
        lpos, lquat = src.link_poses()
        b = self.model.idx.tool_body
        ee = lpos[:, b] + quat_rotate(lquat[:, b], self.model.tip)
        return Observation(st.time, st.q, st.qd, st.body_pos, st.body_quat, st.body_linvel,
                           st.body_angvel, lpos, lquat, ee)

    # ------------------------------------------------------------ world edits
    def reset_world(self, world: int, q: np.ndarray | None = None,
                    body_pos: np.ndarray | None = None,
                    body_quat: np.ndarray | None = None) -> None:
        """Teleport ``world`` (velocities zero); its trajectory is cancelled, q' holds q."""
        self.physics.set_state(world, q=q, body_pos=body_pos, body_quat=body_quat)
        self.traj.hold(world, self.physics.state().q[world])

    def start_trajectory(self, world: int, waypoints: np.ndarray, horizon: float,
                         ident: str = "") -> None:
        """``world`` follows ``waypoints`` (m, 8) over ``horizon`` s from its current time."""
        self.traj.start(world, waypoints, horizon, float(self.times()[world]), ident)

    def copy_world(self, src: TwinState, i: int, worlds) -> None:
        """Copy world ``i`` of ``src`` into ``worlds`` of this state, exactly."""
        _check_compatible(src.model, self.model)
        worlds = np.atleast_1d(np.asarray(worlds, np.int64))
        if worlds.size == 0:
            return
        if worlds.min() < 0 or worlds.max() >= self.nworld:
            raise IndexError(f"worlds {worlds.tolist()} out of range (nworld = {self.nworld})")
        if not 0 <= i < src.nworld:
            raise IndexError(f"world {i} out of range (source nworld = {src.nworld})")
        row = src.physics.get_exact()[i]
        self.physics.set_exact(worlds, np.tile(row, (len(worlds), 1)))
        self.traj.copy_world(src.traj, i, worlds)
        self.seq[worlds] = src.seq[i]

    # ------------------------------------------------------------ files
    def save(self, path: str | Path, worlds=None) -> Path:
        """Write ``worlds`` (default all) to an ``.npz`` file that ``load_state`` reads."""
        idx = np.arange(self.nworld) if worlds is None else np.atleast_1d(worlds)
        m = self.model.mjm
        traj = {f"traj_{k}": v[idx] for k, v in self.traj.arrays().items()}
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz")
        np.savez(path, format=np.array(FORMAT), version=np.array(FORMAT_VERSION),
                 scene_name=np.array(self.model.scene.name),
                 scene_hash=np.array(self.model.scene.hash),
                 layout=np.array([m.nq, m.nv, m.na, m.nu]),
                 body_names=np.array(self.model.body_names, dtype=str),
                 exact=self.physics.get_exact()[idx], seq=self.seq[idx], **traj)
        return path


def make_state(model: TwinModel, nworld: int = 1, *, backend: str | None = None,
               device: str | None = None) -> TwinState:
    """``nworld`` worlds at the scene's initial state, on the model's backend unless given."""
    if isinstance(nworld, bool) or not isinstance(nworld, int | np.integer) or nworld < 1:
        raise ValueError(f"nworld must be a positive integer, got {nworld!r}")
    backend = backend or model.backend
    device = device or model.device
    physics = make_physics(model.scene, backend, int(nworld), device,
                           built=(model.mjm, model.idx))
    traj = TrajectoryBatch(model.scene.robot.q_init, int(nworld))
    return TwinState(model, physics, traj, np.zeros(int(nworld), np.int64))


def fork(state: TwinState, world: int, nworld: int, *, backend: str | None = None,
         device: str | None = None) -> TwinState:
    """A new state of ``nworld`` copies of ``world`` (e.g. the online twin into N virtual ones)."""
    out = make_state(state.model, nworld, backend=backend, device=device)
    out.copy_world(state, world, np.arange(nworld))
    return out


def load_state(model: TwinModel, path: str | Path, *, backend: str | None = None,
               device: str | None = None) -> TwinState:
    """Read a state written by ``TwinState.save`` into new worlds of ``model``."""
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError) as e:
        raise StateFileError(f"{path}: not a readable state file ({e})") from None
    if str(data.get("format", "")) != FORMAT:
        raise StateFileError(f"{path}: not a realissim state file")
    if int(data["version"]) != FORMAT_VERSION:
        raise StateFileError(f"{path}: state format v{int(data['version'])}, this twin reads "
                             f"v{FORMAT_VERSION}")
    m = model.mjm
    if str(data["scene_hash"]) != model.scene.hash:
        raise StateFileError(f"{path}: saved from scene {str(data['scene_name'])!r} "
                             f"(hash {str(data['scene_hash'])}), this twin runs "
                             f"{model.scene.name!r} (hash {model.scene.hash})")
    if data["layout"].tolist() != [m.nq, m.nv, m.na, m.nu] or \
            [str(s) for s in data["body_names"]] != list(model.body_names):
        raise StateFileError(f"{path}: the model's shape differs from the saved one")
    exact = data["exact"]
    state = make_state(model, len(exact), backend=backend, device=device)
    state.physics.set_exact(np.arange(len(exact)), exact)
    state.traj.load({k[5:]: v for k, v in data.items() if k.startswith("traj_")})
    state.seq[:] = data["seq"]
    return state


def _check_compatible(a: TwinModel, b: TwinModel) -> None:
    if a is b:
        return
    if a.scene.hash != b.scene.hash or a.body_names != b.body_names or \
            (a.mjm.nq, a.mjm.nv, a.mjm.nu) != (b.mjm.nq, b.mjm.nv, b.mjm.nu):
        raise ValueError("worlds can only be copied between states of the same scene")
