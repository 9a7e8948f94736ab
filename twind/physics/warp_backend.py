"""mujoco-warp backend: N worlds of one scene as warp arrays, one graph replay per tick.

The model is the same ``build_model(scene)`` MjModel the C backend steps. A tick
(``substeps`` calls of ``mujoco_warp.step``, a wrench scatter before them and a
kinematics pass after them) is captured once into a graph and replayed every
tick: a CUDA graph on the GPU, warp's CPU graph (APIC) on the CPU, where it also
removes the per-kernel Python launch cost (~40x faster than plain launches here).
Per tick the host sends ctrl (N, 7) and the free-body wrench (N, B, 6) and, when
asked, reads one packed state buffer back; everything else stays on the device,
so a renderer can read ``data.xpos`` / ``data.xquat`` without copies.
"""

from __future__ import annotations

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

from realissim.protocol.limits import DOF

from ..scene import Scene
from .base import TwinState
from .model import ModelIndex, build_model

# Most contacts one geom pair can produce, by MuJoCo geom type names (mujoco-warp's
# primitive colliders return at most this many; convex/mesh pairs get a margin).
_PAIR_CONTACTS = {
    ("plane", "sphere"): 1, ("plane", "capsule"): 2, ("plane", "ellipsoid"): 1,
    ("plane", "cylinder"): 4, ("plane", "box"): 8, ("sphere", "sphere"): 1,
    ("sphere", "capsule"): 1, ("sphere", "cylinder"): 1, ("sphere", "box"): 1,
    ("sphere", "ellipsoid"): 1, ("capsule", "capsule"): 2, ("capsule", "box"): 2,
    ("box", "box"): 8,
}
_OTHER_PAIR_CONTACTS = 8
_GEOM_NAMES = {int(getattr(mujoco.mjtGeom, n)): n.removeprefix("mjGEOM_").lower()
               for n in dir(mujoco.mjtGeom) if n.startswith("mjGEOM_")}


def contact_capacity(m: mujoco.MjModel) -> tuple[int, int]:
    """Upper bounds (contacts, constraint rows) per world for model ``m``.

    Counts every geom pair that may collide (contype/conaffinity, different
    bodies, not both static), times the most contacts its collider returns, plus
    explicit pairs; rows add joint limits, friction loss, tendons and equalities.
    An over-estimate only costs memory; an under-estimate drops contacts.
    """
    body, ct, ca = m.geom_bodyid, m.geom_contype, m.geom_conaffinity
    static = m.body_weldid[body] == 0
    weld = m.body_weldid[body]
    ncon = 0
    rows = 0
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if not ((ct[i] & ca[j]) or (ct[j] & ca[i])):
                continue
            if weld[i] == weld[j] or (static[i] and static[j]):
                continue
            pair = tuple(sorted((_GEOM_NAMES[int(m.geom_type[i])],
                                 _GEOM_NAMES[int(m.geom_type[j])]),
                                key=lambda n: (n != "plane", n != "sphere", n)))
            k = _PAIR_CONTACTS.get(pair, _OTHER_PAIR_CONTACTS)
            ncon += k
            rows += k * _rows_per_contact(m, max(m.geom_condim[i], m.geom_condim[j]))
    for p in range(m.npair):
        ncon += _OTHER_PAIR_CONTACTS
        rows += _OTHER_PAIR_CONTACTS * _rows_per_contact(m, int(m.pair_dim[p]))
    rows += int(np.sum(m.jnt_limited)) + int(np.sum(m.dof_frictionloss > 0))
    rows += int(np.sum(m.tendon_limited)) + int(np.sum(m.tendon_frictionloss > 0))
    rows += 6 * m.neq
    return max(ncon, 1), max(rows, 1)


def _rows_per_contact(m: mujoco.MjModel, condim: int) -> int:
    if condim == 1 or m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC:
        return int(condim)
    return 2 * (int(condim) - 1)


# ---------------------------------------------------------------- kernels
@wp.kernel
def _scatter_wrench(wrench: wp.array3d(dtype=wp.float32), body_ids: wp.array(dtype=wp.int32),
                    xfrc: wp.array2d(dtype=wp.spatial_vector)):
    # (N, B, 6) free-body wrenches -> xfrc_applied rows of those bodies
    w, k = wp.tid()
    xfrc[w, body_ids[k]] = wp.spatial_vector(wrench[w, k, 0], wrench[w, k, 1], wrench[w, k, 2],
                                             wrench[w, k, 3], wrench[w, k, 4], wrench[w, k, 5])


@wp.kernel
def _pack_state(qpos: wp.array2d(dtype=wp.float32), qvel: wp.array2d(dtype=wp.float32),
                xpos: wp.array2d(dtype=wp.vec3), xquat: wp.array2d(dtype=wp.quat),
                arm_qpos: wp.array(dtype=wp.int32), arm_qvel: wp.array(dtype=wp.int32),
                body_qpos: wp.array(dtype=wp.int32), body_qvel: wp.array(dtype=wp.int32),
                body_ipos: wp.array(dtype=wp.vec3), out: wp.array2d(dtype=wp.float32)):
    # One row per world: q (7), qd (7), then per free body pos (3), quat wxyz (4),
    # COM velocity (3, world), angular velocity (3, world); then every model body's
    # xpos (3) and xquat (4, wxyz as MuJoCo stores it) for link_poses().
    w = wp.tid()
    for j in range(7):
        out[w, j] = qpos[w, arm_qpos[j]]
        out[w, 7 + j] = qvel[w, arm_qvel[j]]
    nb = body_qpos.shape[0]
    for k in range(nb):
        pa = body_qpos[k]
        va = body_qvel[k]
        o = 14 + 13 * k
        # warp quaternions are (x, y, z, w); MuJoCo's qpos stores (w, x, y, z)
        q = wp.quat(qpos[w, pa + 4], qpos[w, pa + 5], qpos[w, pa + 6], qpos[w, pa + 3])
        # free-joint qvel: body-origin velocity (world), angular velocity (body frame)
        v_origin = wp.vec3(qvel[w, va], qvel[w, va + 1], qvel[w, va + 2])
        omega = wp.quat_rotate(q, wp.vec3(qvel[w, va + 3], qvel[w, va + 4], qvel[w, va + 5]))
        v_com = v_origin + wp.cross(omega, wp.quat_rotate(q, body_ipos[k]))
        for c in range(7):
            out[w, o + c] = qpos[w, pa + c]
        for c in range(3):
            out[w, o + 7 + c] = v_com[c]
            out[w, o + 10 + c] = omega[c]
    o = 14 + 13 * nb
    for i in range(xpos.shape[1]):
        for c in range(3):
            out[w, o + 7 * i + c] = xpos[w, i][c]
        # xquat is stored as MuJoCo's (w, x, y, z) in warp's 4 components, unchanged
        for c in range(4):
            out[w, o + 7 * i + 3 + c] = xquat[w, i][c]


# ---------------------------------------------------------------- backend
class WarpPhysics:
    """N worlds of one scene on a warp device (``"cuda"``, ``"cuda:1"`` or ``"cpu"``).

    ``graph=False`` launches kernels one by one (for debugging); ``nconmax`` / ``njmax``
    override the per-world contact and constraint-row capacity from ``contact_capacity``.
    ``data`` (mujoco_warp Data) and ``mjw_model`` are public for GPU-side readers.
    """

    name = "mujoco-warp"

    def __init__(self, scene: Scene, nworld: int = 1, device: str = "cuda",
                 graph: bool = True, nconmax: int | None = None, njmax: int | None = None,
                 built: tuple[mujoco.MjModel, ModelIndex] | None = None):
        if isinstance(nworld, bool) or not isinstance(nworld, int | np.integer) or nworld < 1:
            raise ValueError(f"nworld must be a positive integer, got {nworld!r}")
        wp.init()
        try:
            self.device = wp.get_device(device)
        except (RuntimeError, ValueError) as e:
            raise ValueError(f"device {device!r} is not available to warp: {e}") from None
        self.scene = scene
        self.model, self.idx = built or build_model(scene)
        if self.model.nu != DOF:
            raise ValueError(f"model has {self.model.nu} actuators, expected {DOF} arm drives")
        self.nworld = int(nworld)
        self.nbody = len(scene.bodies)
        self.substeps = scene.physics.substeps
        self.tick_dt = self.substeps * self.model.opt.timestep
        ncon_bound, rows_bound = contact_capacity(self.model)
        self.nconmax = int(nconmax or ncon_bound)
        self.njmax = int(njmax or rows_bound)
        # Host copy of the initial state of one world, reused by reset().
        self._d0 = mujoco.MjData(self.model)
        self._init_host(self._d0)
        self._qpos0 = self._d0.qpos.astype(np.float32)
        # float32 time on the device loses resolution within hours; keep it here.
        self._time = np.zeros(self.nworld)
        self._wrench_zero = True
        self._graph = None
        n, b, m = self.nworld, self.nbody, self.model
        with wp.ScopedDevice(self.device):
            self.mjw_model = mjw.put_model(m)
            self.data = mjw.put_data(m, self._d0, nworld=n, nconmax=self.nconmax,
                                     njmax=self.njmax)
            i32 = wp.int32
            self._body_ids = wp.array(self.idx.body_ids.astype(np.int32), dtype=i32)
            self._arm_qpos = wp.array(self.idx.arm_qpos.astype(np.int32), dtype=i32)
            self._arm_qvel = wp.array(self.idx.arm_qvel.astype(np.int32), dtype=i32)
            self._body_qpos = wp.array(self.idx.body_qpos.astype(np.int32), dtype=i32)
            self._body_qvel = wp.array(self.idx.body_qvel.astype(np.int32), dtype=i32)
            self._body_ipos = wp.array(m.body_ipos[self.idx.body_ids].astype(np.float32),
                                       dtype=wp.vec3)
            # Device inputs the graph reads, and the packed state it leaves for state().
            self._wrench = wp.zeros((n, b, 6), dtype=wp.float32)
            self._nlink = m.nbody
            self._packed = wp.zeros((n, 14 + 13 * b + 7 * m.nbody), dtype=wp.float32)
            pinned = self.device.is_cuda
            self._ctrl_host = wp.zeros((n, DOF), dtype=wp.float32, device="cpu", pinned=pinned)
            self._wrench_host = wp.zeros((n, b, 6), dtype=wp.float32, device="cpu",
                                         pinned=pinned)
            self._packed_host = wp.zeros(self._packed.shape, dtype=wp.float32, device="cpu",
                                         pinned=pinned)
            # recorded after each tick's host->device copies (CUDA): the staging buffers
            # may be rewritten only once the previous copies have read them
            self._inputs_read = wp.Event(self.device) if self.device.is_cuda else None
            self._inputs_pending = False
            self._host_fresh = False  # _packed_host holds the current state
            self._snaps: list | None = None  # snapshot() buffers, made on first use
            self._snap_count = 0
            # One uncaptured tick loads every kernel, so capture records launches only.
            self._tick()
            wp.launch(_pack_state, dim=n, inputs=self._pack_inputs())
            wp.synchronize_device(self.device)
            d = self.data
            d.qpos.assign(np.tile(self._qpos0, (n, 1)))
            d.ctrl.assign(np.tile(self._d0.ctrl.astype(np.float32), (n, 1)))
            for arr in (d.qvel, d.qacc_warmstart, d.xfrc_applied, d.act, d.time, d.overflow):
                if arr.size:
                    arr.zero_()
            mjw.kinematics(self.mjw_model, self.data)
            if graph:
                with wp.ScopedCapture(device=self.device) as cap:
                    self._tick()
                self._graph = cap.graph

    # ------------------------------------------------------------ setup helpers
    def _init_host(self, d: mujoco.MjData) -> None:
        mujoco.mj_resetData(self.model, d)
        q0 = self.scene.robot.q_init
        d.qpos[self.idx.arm_qpos] = q0
        d.ctrl[:] = q0
        for body, adr in zip(self.scene.bodies, self.idx.body_qpos):
            d.qpos[adr : adr + 3] = body.init.pos
            d.qpos[adr + 3 : adr + 7] = body.init.quat
        mujoco.mj_forward(self.model, d)

    def _tick(self) -> None:
        """The captured work of one tick (runs on the current device)."""
        n, b = self.nworld, self.nbody
        wp.launch(_scatter_wrench, dim=(n, b),
                  inputs=[self._wrench, self._body_ids, self.data.xfrc_applied])
        for _ in range(self.substeps):
            mjw.step(self.mjw_model, self.data)
        # poses of this tick's end, for link_poses() and renderers reading data.xpos
        mjw.kinematics(self.mjw_model, self.data)

    def _pack_inputs(self) -> list:
        d = self.data
        return [d.qpos, d.qvel, d.xpos, d.xquat, self._arm_qpos, self._arm_qvel,
                self._body_qpos, self._body_qvel, self._body_ipos, self._packed]

    def _fetch(self) -> np.ndarray:
        """The packed state of every world on the host: one kernel, one copy per change."""
        if not self._host_fresh:
            with wp.ScopedDevice(self.device):
                wp.launch(_pack_state, dim=self.nworld, inputs=self._pack_inputs())
                wp.copy(self._packed_host, self._packed)
                wp.synchronize_device(self.device)
            self._host_fresh = True
        return self._packed_host.numpy()

    def _check_world(self, world: int) -> int:
        if isinstance(world, bool) or not isinstance(world, int | np.integer):
            raise TypeError(f"world must be an integer, got {world!r}")
        if not 0 <= world < self.nworld:
            raise IndexError(f"world {world} out of range (nworld = {self.nworld})")
        return int(world)

    def _write_world(self, w: int, qpos: np.ndarray, ctrl: np.ndarray | None,
                     reset_time: bool = False) -> None:
        """Teleport world ``w`` to ``qpos`` at rest (no kinematics update)."""
        d = self.data
        self._host_fresh = False
        d.qpos[w].assign(qpos.astype(np.float32))
        d.qvel[w].zero_()
        d.qacc_warmstart[w].zero_()
        d.xfrc_applied[w].zero_()
        if reset_time:
            d.time[w : w + 1].zero_()
        if d.act.shape[1]:
            d.act[w].zero_()
        if ctrl is not None:
            d.ctrl[w].assign(ctrl.astype(np.float32))

    # ------------------------------------------------------------ Physics API
    def reset(self, world: int) -> None:
        """Put world ``world`` back at the scene's initial robot q and body poses."""
        w = self._check_world(world)
        with wp.ScopedDevice(self.device):
            self._write_world(w, self._qpos0, self._d0.ctrl, reset_time=True)
            self._time[w] = 0.0
            mjw.kinematics(self.mjw_model, self.data)

    def step(self, q_des: np.ndarray | wp.array, wrench: np.ndarray | wp.array | None = None
             ) -> None:
        """Advance every world one tick toward ``q_des`` with ``wrench`` on the free bodies.

        Inputs may be numpy arrays (q_des (N, 7) or (7,), wrench (N, B, 6)) or float32
        warp arrays of those shapes on this backend's device (no host round trip).
        """
        n, b = self.nworld, self.nbody
        with wp.ScopedDevice(self.device):
            if self._inputs_pending:
                wp.synchronize_event(self._inputs_read)
            if isinstance(q_des, wp.array):
                self._check_device_array("q_des", q_des, (n, DOF))
                wp.copy(self.data.ctrl, q_des)
            else:
                q = _as_array("q_des", q_des, (n, DOF))
                self._ctrl_host.numpy()[:] = q
                wp.copy(self.data.ctrl, self._ctrl_host)
            if wrench is None:
                if not self._wrench_zero:
                    self._wrench.zero_()
                    self._wrench_zero = True
            elif isinstance(wrench, wp.array):
                self._check_device_array("wrench", wrench, (n, b, 6))
                wp.copy(self._wrench, wrench)
                self._wrench_zero = False
            else:
                self._wrench_host.numpy()[:] = _as_array("wrench", wrench, (n, b, 6))
                wp.copy(self._wrench, self._wrench_host)
                self._wrench_zero = False
            if self._inputs_read is not None:
                wp.get_stream(self.device).record_event(self._inputs_read)
                self._inputs_pending = True
            self._host_fresh = False
            if self._graph is not None:
                wp.capture_launch(self._graph)
            else:
                self._tick()
        self._time += self.tick_dt

    def _check_device_array(self, what: str, a: wp.array, shape: tuple) -> None:
        if a.device != self.device or a.dtype != wp.float32 or tuple(a.shape) != shape:
            raise ValueError(f"{what}: expected a float32 warp array of shape {shape} on "
                             f"{self.device}, got {a.dtype.__name__} {tuple(a.shape)} on "
                             f"{a.device}")

    def times(self) -> np.ndarray:
        """Sim time of every world (N,), kept in float64 on the host."""
        return self._time.copy()

    def state(self) -> TwinState:
        """A copy of the state of every world (one device->host copy, shared with link_poses)."""
        return self._unpack_state(self._fetch(), self._time.copy())

    def _unpack_state(self, packed: np.ndarray, time: np.ndarray) -> TwinState:
        n, b = self.nworld, self.nbody
        p = packed[:, : 14 + 13 * b].astype(np.float64)
        bodies = p[:, 14:].reshape(n, b, 13)
        c = np.ascontiguousarray
        return TwinState(time=time, q=c(p[:, :7]), qd=c(p[:, 7:14]),
                         body_pos=c(bodies[..., 0:3]), body_quat=c(bodies[..., 3:7]),
                         body_linvel=c(bodies[..., 7:10]), body_angvel=c(bodies[..., 10:13]))

    def set_state(self, world: int, q: np.ndarray | None = None,
                  body_pos: np.ndarray | None = None, body_quat: np.ndarray | None = None
                  ) -> None:
        """Teleport one world; all velocities are zeroed and q' follows q."""
        w = self._check_world(world)
        b = self.nbody
        qpos = self.data.qpos[w].numpy().astype(np.float64)
        ctrl = None
        if q is not None:
            q = _as_array("q", q, (DOF,))
            qpos[self.idx.arm_qpos] = q
            ctrl = q
        if body_pos is not None:
            body_pos = _as_array("body_pos", body_pos, (b, 3))
        if body_quat is not None:
            body_quat = _as_array("body_quat", body_quat, (b, 4))
            norm = np.linalg.norm(body_quat, axis=1, keepdims=True)
            if np.any(norm < 1e-9):
                raise ValueError("body_quat: zero quaternion")
            body_quat = body_quat / norm
        for k, adr in enumerate(self.idx.body_qpos):
            if body_pos is not None:
                qpos[adr : adr + 3] = body_pos[k]
            if body_quat is not None:
                qpos[adr + 3 : adr + 7] = body_quat[k]
        with wp.ScopedDevice(self.device):
            self._write_world(w, qpos, ctrl)
            mjw.kinematics(self.mjw_model, self.data)

    def link_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions and quaternions of every model body, per world."""
        return self._unpack_links(self._fetch())

    def _unpack_links(self, packed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        links = packed[:, 14 + 13 * self.nbody :].reshape(self.nworld, self._nlink, 7)
        links = links.astype(np.float64)
        return np.ascontiguousarray(links[..., :3]), np.ascontiguousarray(links[..., 3:])

    # ------------------------------------------------------------ exact state
    def _exact_parts(self) -> list:
        d = self.data
        return [d.qpos, d.qvel, d.act, d.qacc_warmstart, d.ctrl]

    def get_exact(self) -> np.ndarray:
        """(N, S) float64 in MuJoCo's ``EXACT_STATE`` layout: time, qpos, qvel, act,
        qacc_warmstart, ctrl (the device holds float32)."""
        return self._exact_rows(self._time, self._exact_parts())

    def _exact_rows(self, time: np.ndarray, parts: list) -> np.ndarray:
        rows = [time[:, None]] + [a.numpy().reshape(self.nworld, -1).astype(np.float64)
                                  for a in parts]
        return np.concatenate(rows, axis=1)

    def snapshot(self) -> _CopiedSnapshot:
        """Every world now, copied in stream order (pinned host memory; the exact state on
        the device): readable while the next tick runs. Two are kept, then reused."""
        if self._snaps is None:
            with wp.ScopedDevice(self.device):
                pinned = self.device.is_cuda
                self._snaps = [
                    (wp.zeros(self._packed.shape, dtype=wp.float32, device="cpu", pinned=pinned),
                     [wp.empty_like(a) for a in self._exact_parts()],
                     wp.Event(self.device) if self.device.is_cuda else None)
                    for _ in range(2)]
        host, exact, event = self._snaps[self._snap_count % 2]
        with wp.ScopedDevice(self.device):
            wp.launch(_pack_state, dim=self.nworld, inputs=self._pack_inputs())
            wp.copy(host, self._packed)
            for dst, src in zip(exact, self._exact_parts()):
                if src.size:
                    wp.copy(dst, src)
            if event is not None:
                wp.get_stream(self.device).record_event(event)
        self._snap_count += 1
        return _CopiedSnapshot(self, self._snap_count, self._time.copy(), host, exact, event)

    def set_exact(self, worlds, rows: np.ndarray) -> None:
        """Write exact state rows (len(worlds), S) into ``worlds``."""
        rows = np.atleast_2d(np.asarray(rows, np.float64))
        worlds = [self._check_world(int(w)) for w in np.atleast_1d(worlds)]
        m = self.model
        sizes = [m.nq, m.nv, m.na, m.nv, m.nu]
        if rows.shape != (len(worlds), 1 + sum(sizes)):
            raise ValueError(f"exact state rows must be ({len(worlds)}, {1 + sum(sizes)}), "
                             f"got {rows.shape}")
        self._host_fresh = False
        # one copy per array for all the worlds (a copy per world and array cost ~0.1 s
        # per 1000 worlds: the eval resets every world of a batch); a world named twice
        # takes its last row, as row-by-row writes would
        ids = np.asarray(worlds, np.int64)
        _, first_of_reversed = np.unique(ids[::-1], return_index=True)
        keep = len(ids) - 1 - first_of_reversed
        ids, rows = ids[keep], rows[keep]
        every = len(ids) == self.nworld
        self._time[ids] = rows[:, 0]
        with wp.ScopedDevice(self.device):
            o = 1
            for arr, n in zip(self._exact_parts(), sizes):
                if n:
                    host = np.empty(arr.shape, np.float32) if every else arr.numpy().copy()
                    host[ids] = rows[:, o:o + n]
                    arr.assign(host)
                o += n
            if every:
                self.data.xfrc_applied.zero_()
            else:
                forces = self.data.xfrc_applied.numpy().copy()
                forces[ids] = 0.0
                self.data.xfrc_applied.assign(forces)
            mjw.kinematics(self.mjw_model, self.data)

    def unstable(self) -> np.ndarray:
        """(N,) bool: worlds whose state is no longer finite."""
        st = self.state()
        return ~(np.isfinite(st.q).all(1) & np.isfinite(st.body_pos).all((1, 2))
                 & np.isfinite(st.body_quat).all((1, 2)))

    def overflow(self) -> np.ndarray:
        """mujoco-warp's per-world overflow bitmask (``mujoco_warp.OverflowType``); 0 = none."""
        return self.data.overflow.numpy().copy()


class _CopiedSnapshot:
    """A ``WarpPhysics.snapshot()``: its buffers hold the worlds of one tick until the
    backend reuses them two snapshots later (reads then are refused)."""

    copies = True

    def __init__(self, physics: WarpPhysics, number: int, time: np.ndarray, host, exact: list,
                 event):
        self._physics, self._number, self._time = physics, number, time
        self._host, self._exact, self._event = host, exact, event

    def _ready(self) -> WarpPhysics:
        if self._physics._snap_count - self._number >= 2:
            raise RuntimeError("snapshot read after two newer ones reused its buffers")
        if self._event is not None:
            wp.synchronize_event(self._event)  # this tick's copies, not the ticks after it
        return self._physics

    def state(self) -> TwinState:
        """The state of every world at the snapshot."""
        return self._ready()._unpack_state(self._host.numpy(), self._time.copy())

    def link_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World poses of every model body at the snapshot."""
        return self._ready()._unpack_links(self._host.numpy())

    def exact(self) -> np.ndarray:
        """(N, S) float64 exact state rows at the snapshot (waits for the device: rare)."""
        return self._ready()._exact_rows(self._time, self._exact)


# Overflow bits that mean a buffer was too small (the others report solver iteration limits).
BUFFER_OVERFLOWS = int(mjw.OverflowType.NEFC | mjw.OverflowType.NJMAX_NNZ
                       | mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE
                       | mjw.OverflowType.CCD)


def _as_array(what: str, a: np.ndarray, shape: tuple) -> np.ndarray:
    """``a`` as float64 broadcast to ``shape``, or a ValueError naming ``what``."""
    try:
        arr = np.broadcast_to(np.asarray(a, dtype=np.float64), shape)
    except (TypeError, ValueError):
        got = getattr(a, "shape", type(a).__name__)
        raise ValueError(f"{what}: expected shape {shape}, got {got}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: contains NaN or infinite values")
    return arr
