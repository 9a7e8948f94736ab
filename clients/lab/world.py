"""The lab's physical world: its own MuJoCo model and a Franka-like joint impedance controller.

Nothing here comes from the twin: the table, the T-block (box composite for
contact, a T-prism mesh for looks), masses, frictions and lights are the lab's
own, and the robot is driven by torques computed each 1 kHz step, the way
Franka's internal controller does, not by MuJoCo position actuators.
"""

from __future__ import annotations

import glob
import math
import os
import site
import threading
from functools import lru_cache

import mujoco
import numpy as np

from realissim.protocol.limits import DOF, JOINT_NAMES, Q_MAX, Q_MIN, TAU_MAX
from realissim.protocol.messages import BodyState
from realissim.protocol.poses import quat_from_yaw

from .config import BlockCfg, LabConfig
from .optics import mujoco_camera_quat

# links that can touch the block (the rest never reach table height with the tool down)
CONTACT_LINKS = ("panda_link6", "panda_link7", "panda_hand")
FINGERS = ("panda_leftfinger", "panda_rightfinger")
TOOL_GEOM = "pusher"
# contact bits: (contype, conaffinity) chosen so that the table touches the block and
# the tool, the block touches everything, and the arm touches only the block
_TABLE, _BLOCK, _TOOL, _ARM = 1, 2, 4, 8
_BITS = {"table": (_TABLE, 0), "block": (_BLOCK, _TABLE | _TOOL | _ARM),
         "tool": (_TOOL, _TABLE | _BLOCK), "arm": (_ARM, _BLOCK)}
# geom groups: 1 robot, 2 visual meshes, 3 collision-only shapes (hidden by default)
_G_ROBOT, _G_VISUAL, _G_COLLISION = 1, 2, 3


class CommandError(ValueError):
    """A robot command the lab refuses (shape, NaN, joint limit, discontinuous jump)."""


@lru_cache(maxsize=1)
def franka_urdf() -> str:
    """Path of example-robot-data's Panda URDF (mesh collisions, used here for looks too).

    ``REALISSIM_PANDA_URDF`` (a URDF inside a copied ``panda_description``) points to
    the description on machines without the package; its ``panda.urdf`` sibling is used.
    """
    env = os.environ.get("REALISSIM_PANDA_URDF")
    if env:
        path = os.path.join(os.path.dirname(env), "panda.urdf")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"REALISSIM_PANDA_URDF={env!r}: no panda.urdf beside it")
        return path
    rel = "cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf"
    for root in [*site.getsitepackages(), site.getusersitepackages()]:
        hits = glob.glob(os.path.join(root, rel))
        if hits:
            return hits[0]
    raise FileNotFoundError("Franka Panda URDF not found: pip install example-robot-data-loaders")


def tblock_prism(b: BlockCfg) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and outward faces of the T as a flat-shaded prism (own vertices per face)."""
    bw, bh = b.bar
    sw, sh = b.stem
    # outline, counter-clockwise seen from above; the body origin is the bar's lower-edge centre
    ring = np.array([[-bw / 2, 0], [-sw / 2, 0], [-sw / 2, -sh], [sw / 2, -sh], [sw / 2, 0],
                     [bw / 2, 0], [bw / 2, bh], [-bw / 2, bh]])
    caps = [(1, 2, 3), (1, 3, 4), (0, 1, 7), (1, 4, 7), (4, 6, 7), (4, 5, 6)]
    verts, faces = [], []

    def add(poly: list[np.ndarray], tris: list[tuple[int, int, int]]) -> None:
        base = len(verts)
        verts.extend(poly)
        faces.extend([(base + a, base + b_, base + c) for a, b_, c in tris])

    z0, z1 = 0.0, b.height
    add([np.array([x, y, z1]) for x, y in ring], caps)  # top, normal +z
    add([np.array([x, y, z0]) for x, y in ring], [(a, c, b_) for a, b_, c in caps])  # bottom
    for i in range(len(ring)):
        (x0, y0), (x1, y1) = ring[i], ring[(i + 1) % len(ring)]
        if abs(x1 - x0) < 1e-12 and abs(y1 - y0) < 1e-12:
            continue
        quad = [np.array([x0, y0, z0]), np.array([x1, y1, z0]), np.array([x1, y1, z1]),
                np.array([x0, y0, z1])]
        add(quad, [(0, 1, 2), (0, 2, 3)])
    return np.array(verts), np.array(faces, dtype=np.int32)


def tblock_inertia(b: BlockCfg, mass: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass (body frame) and full inertia about it of a uniform-density T."""
    h = b.height
    boxes = [((0.0, b.bar[1] / 2, h / 2), (b.bar[0], b.bar[1], h)),
             ((0.0, -b.stem[1] / 2, h / 2), (b.stem[0], b.stem[1], h))]
    vols = np.array([sx * sy * sz for _, (sx, sy, sz) in boxes])
    masses = mass * vols / vols.sum()
    centres = np.array([c for c, _ in boxes])
    com = (masses[:, None] * centres).sum(0) / mass
    inertia = np.zeros((3, 3))
    for mi, c, (_, (sx, sy, sz)) in zip(masses, centres, boxes):
        own = mi / 12 * np.diag([sy**2 + sz**2, sx**2 + sz**2, sx**2 + sy**2])
        r = c - com
        inertia += own + mi * (r @ r * np.eye(3) - np.outer(r, r))
    return com, inertia


def build_spec(cfg: LabConfig) -> mujoco.MjSpec:
    """MjSpec of the lab cell: table, Franka with pusher, T-block, lights, real cameras."""
    gap = cfg.gap
    spec = mujoco.MjSpec.from_file(franka_urdf())
    spec.compiler.fusestatic = False  # keep panda_hand: the tool is mounted on it
    # The URDF parser skips <visual> (its .dae meshes are unreadable to MuJoCo anyway), so
    # the robot is drawn with its STL collision meshes. Keep every geom at compile time:
    # the lab's visual-only geoms (no contacts) must survive.
    spec.compiler.discardvisual = False
    pkg = os.path.dirname(os.path.dirname(franka_urdf()))
    for mesh in spec.meshes:
        # URDF paths are package://example-robot-data/robots/panda_description/<rel>
        mesh.file = os.path.join(pkg, mesh.file.split("panda_description/", 1)[-1])
    ph = cfg.physics
    spec.option.timestep = ph.timestep
    spec.option.integrator = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                              "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                              "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
                              "rk4": mujoco.mjtIntegrator.mjINT_RK4}[ph.integrator]
    spec.option.cone = (mujoco.mjtCone.mjCONE_ELLIPTIC if ph.cone == "elliptic"
                        else mujoco.mjtCone.mjCONE_PYRAMIDAL)
    spec.option.iterations = ph.iterations
    spec.option.impratio = ph.impratio
    spec.option.gravity = [0.0, 0.0, -9.81]

    for name in FINGERS:
        body = spec.body(name)
        if body is not None:
            spec.delete(body)

    rb = cfg.robot
    for g in spec.geoms:
        g.group = _G_ROBOT
        g.rgba = [*rb.color, 1.0]
        g.contype, g.conaffinity = 0, 0
    for name in CONTACT_LINKS:
        for g in spec.body(name).geoms:
            g.contype, g.conaffinity = _BITS["arm"]
    for j, name in enumerate(JOINT_NAMES):
        jt = spec.joint(name)
        jt.armature = rb.armature
        jt.frictionloss = rb.joint_friction
        act = spec.add_actuator(name=f"motor{j + 1}", target=name,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_motor()
        act.ctrllimited = True
        act.ctrlrange = [-TAU_MAX[j], TAU_MAX[j]]

    tool = rb.tool
    link = spec.body(tool.link)
    if link is None:
        raise ValueError(f"robot.tool.link: the Franka has no body {tool.link!r}")
    link.add_geom(name=TOOL_GEOM, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=[tool.radius, tool.length / 2, 0], pos=[0, 0, tool.length / 2],
                  mass=0.12, rgba=[*tool.color, 1.0], group=_G_ROBOT,
                  friction=[tool.friction * gap.friction_scale, 0.005, 0.0001],
                  contype=_BITS["tool"][0], conaffinity=_BITS["tool"][1], condim=3)

    _add_table(spec, cfg)
    _add_block(spec, cfg)
    _add_lights_and_cameras(spec, cfg)
    return spec


def _add_table(spec: mujoco.MjSpec, cfg: LabConfig) -> None:
    t = cfg.table
    c1 = np.clip(np.array(t.color) * (1 + t.grain), 0, 1)
    c2 = np.clip(np.array(t.color) * (1 - t.grain), 0, 1)
    spec.add_texture(name="table_tex", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT, mark=mujoco.mjtMark.mjMARK_RANDOM,
                     random=0.35, rgb1=c1, rgb2=c1, markrgb=c2, width=256, height=256)
    mat = spec.add_material(name="table_mat", texrepeat=[4, 4], specular=0.15, shininess=0.2)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "table_tex"
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[t.size[0] / 2, t.size[1] / 2, t.thickness / 2],
        pos=[t.center[0], t.center[1], -t.thickness / 2], material="table_mat",
        friction=[t.friction * cfg.gap.friction_scale, 0.005, 0.0001],
        contype=_BITS["table"][0], conaffinity=_BITS["table"][1], condim=3, group=_G_VISUAL)
    # the floor and a backdrop so the cameras see a room, not a void
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[4, 4, 0.1],
                            pos=[0, 0, -0.75], rgba=[0.32, 0.33, 0.35, 1], contype=0,
                            conaffinity=0, group=_G_VISUAL)
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[0.72, 0.73, 0.75],
                     rgb2=[0.35, 0.36, 0.38], width=64, height=64)


def _add_block(spec: mujoco.MjSpec, cfg: LabConfig) -> None:
    b, gap = cfg.block, cfg.gap
    dx, dy, dyaw = gap.block_offset
    pos = [b.init_xy[0] + dx, b.init_xy[1] + dy, 0.0]
    body = spec.worldbody.add_body(name=b.name, pos=pos,
                                   quat=quat_from_yaw(math.radians(b.init_yaw_deg + dyaw)))
    body.add_freejoint(name=f"{b.name}_free")
    mass = b.mass * gap.mass_scale
    com, inertia = tblock_inertia(b, mass)
    body.explicitinertial = True
    body.mass = mass
    body.ipos = com
    body.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2],
                        inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    fr = [b.friction * gap.friction_scale, 0.005, 0.0001]
    ct, ca = _BITS["block"]
    for name, (sx, sy), cy in (("bar", b.bar, b.bar[1] / 2), ("stem", b.stem, -b.stem[1] / 2)):
        body.add_geom(name=f"{b.name}_{name}", type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[sx / 2, sy / 2, b.height / 2], pos=[0, cy, b.height / 2],
                      friction=fr, contype=ct, conaffinity=ca, condim=3, group=_G_COLLISION,
                      rgba=[*b.color, 1.0])
    verts, faces = tblock_prism(b)
    spec.add_mesh(name=f"{b.name}_mesh", uservert=verts.ravel().tolist(),
                  userface=faces.ravel().tolist(),
                  inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
    spec.add_material(name=f"{b.name}_mat", rgba=[*b.color, 1.0], specular=b.specular,
                      shininess=0.3)
    body.add_geom(name=f"{b.name}_visual", type=mujoco.mjtGeom.mjGEOM_MESH,
                  meshname=f"{b.name}_mesh", material=f"{b.name}_mat", contype=0,
                  conaffinity=0, group=_G_VISUAL, mass=0)


def _add_lights_and_cameras(spec: mujoco.MjSpec, cfg: LabConfig) -> None:
    s = cfg.gap.light_scale
    spec.visual.headlight.active = 1
    spec.visual.headlight.ambient = [min(1.0, cfg.ambient * s)] * 3
    spec.visual.headlight.diffuse = [min(1.0, 0.08 * s)] * 3
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.visual.quality.shadowsize = cfg.render.shadow_size
    spec.visual.quality.offsamples = cfg.render.msaa
    for i, lt in enumerate(cfg.lights):
        d = lt.target - lt.pos
        spec.worldbody.add_light(name=f"light{i}", pos=lt.pos, dir=d / np.linalg.norm(d),
                                 diffuse=[min(1.0, lt.diffuse * s)] * 3,
                                 specular=[min(1.0, lt.specular * s)] * 3,
                                 castshadow=bool(lt.castshadow and cfg.render.shadows),
                                 cutoff=lt.cutoff_deg, exponent=1.0)
    spec.visual.global_.offwidth = max(c.width for c in cfg.cameras)
    spec.visual.global_.offheight = max(c.height for c in cfg.cameras)
    for c in cfg.cameras:
        # fovy only matters to viewers: the renderer sets the exact frustum from K
        fovy = math.degrees(2 * math.atan((c.height / 2) / c.K[1, 1]))
        spec.worldbody.add_camera(name=c.name, pos=c.T_world_cam[:3, 3],
                                  quat=mujoco_camera_quat(c.T_world_cam), fovy=fovy)
    # the scene's extent sets the near plane; keep it small enough for close objects
    spec.visual.map.znear = 0.01


class LabWorld:
    """The lab's physics and robot controller; one world, stepped at the config's timestep."""

    def __init__(self, cfg: LabConfig):
        self.cfg = cfg
        self.model = build_spec(cfg).compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.dt = float(m.opt.timestep)
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
        qadr = [int(m.jnt_qposadr[j]) for j in jids]
        vadr = [int(m.jnt_dofadr[j]) for j in jids]
        # the URDF's arm joints come first; slices keep the 1 kHz loop free of fancy indexing
        if qadr != list(range(qadr[0], qadr[0] + DOF)) or vadr != list(range(vadr[0],
                                                                             vadr[0] + DOF)):
            raise RuntimeError("lab model: the arm joints are not contiguous in qpos/qvel")
        self._q = slice(qadr[0], qadr[0] + DOF)
        self._v = slice(vadr[0], vadr[0] + DOF)
        self.block_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, cfg.block.name)
        bj = int(m.body_jntadr[self.block_body])
        self._bq = int(m.jnt_qposadr[bj])
        self._bv = int(m.jnt_dofadr[bj])
        self.tool_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, TOOL_GEOM)
        self.tool_body = int(m.geom_bodyid[self.tool_geom])
        act0 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "motor1")
        self._u = slice(act0, act0 + DOF)
        self._kp = np.array(cfg.robot.stiffness, np.float64)
        self._kd = np.array(cfg.robot.damping, np.float64)
        self._lock = threading.Lock()  # guards data against a concurrent snapshot
        self.nstep = 0
        self.reset()

    # ------------------------------------------------------------ state
    @property
    def time(self) -> float:
        """Simulated seconds since the last reset (step count x timestep, no drift)."""
        return self.nstep * self.dt

    def reset(self) -> None:
        """Back to the configured start: robot at q_init holding still, block at its start pose."""
        with self._lock:
            mujoco.mj_resetData(self.model, self.data)
            self.data.qpos[self._q] = self.cfg.robot.q_init
            mujoco.mj_forward(self.model, self.data)
            self.nstep = 0
            self._target = (np.array(self.cfg.robot.q_init, np.float64), np.zeros(DOF))

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured joint positions and velocities (copies)."""
        d = self.data
        return d.qpos[self._q].copy(), d.qvel[self._v].copy()

    @property
    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint position and velocity targets the controller tracks now."""
        q, dq = self._target
        return q.copy(), dq.copy()

    def set_target(self, q, dq=None) -> None:
        """Track joint positions ``q`` (and velocities ``dq``); CommandError if refused."""
        try:
            q = np.asarray(q, np.float64).reshape(-1)
            dq = np.zeros(DOF) if dq is None else np.asarray(dq, np.float64).reshape(-1)
        except (TypeError, ValueError) as e:
            raise CommandError(f"joint target is not numeric ({e})") from None
        if q.shape != (DOF,) or dq.shape != (DOF,):
            raise CommandError(f"joint target needs {DOF} values in q and dq, got "
                               f"{q.size} and {dq.size}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            raise CommandError("joint target contains NaN or Inf")
        bad = np.flatnonzero((q < Q_MIN) | (q > Q_MAX))
        if bad.size:
            j = int(bad[0])
            raise CommandError(f"joint {j + 1} target {q[j]:.4f} rad is outside the Franka "
                               f"limit [{Q_MIN[j]:.4f}, {Q_MAX[j]:.4f}]")
        jump = np.abs(q - self.data.qpos[self._q])
        j = int(np.argmax(jump))
        if jump[j] > self.cfg.robot.max_target_jump:
            raise CommandError(f"joint {j + 1} target is {jump[j]:.3f} rad from the measured "
                               f"position (max {self.cfg.robot.max_target_jump} rad): "
                               "discontinuous command refused")
        self._target = (q, dq)  # one reference swap: safe against the stepping thread

    # ------------------------------------------------------------ stepping
    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps, the joint controller computing torques every step."""
        m, d = self.model, self.data
        qs, vs, us = self._q, self._v, self._u
        kp, kd = self._kp, self._kd
        with self._lock:
            for _ in range(n):
                q_des, dq_des = self._target
                mujoco.mj_step1(m, d)  # positions, velocities, bias forces of this state
                # joint impedance + gravity/Coriolis compensation; the motors saturate at TAU_MAX
                d.ctrl[us] = (kp * (q_des - d.qpos[qs]) + kd * (dq_des - d.qvel[vs])
                              + d.qfrc_bias[vs])
                mujoco.mj_step2(m, d)
            self.nstep += n

    def snapshot(self) -> tuple[float, np.ndarray]:
        """(sim time, qpos copy): everything a renderer needs, taken between steps."""
        with self._lock:
            return self.time, self.data.qpos.copy()

    # ------------------------------------------------------------ ground truth
    def block_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Block origin position and quaternion (w, x, y, z) in the world."""
        a = self._bq
        return self.data.qpos[a:a + 3].copy(), self.data.qpos[a + 3:a + 7].copy()

    def bodies(self) -> BodyState:
        """Ground-truth pose and twist of the block (linvel of its centre of mass, world)."""
        d, a, v, b = self.data, self._bq, self._bv, self.block_body
        pos, quat = d.qpos[a:a + 3].copy(), d.qpos[a + 3:a + 7].copy()
        # from qpos, not xmat: after mj_step2 the kinematics are one step old
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, quat)
        R = R.reshape(3, 3)
        w_world = R @ d.qvel[v + 3:v + 6]  # free-joint angular velocity is body-local
        v_com = d.qvel[v:v + 3] + np.cross(w_world, R @ self.model.body_ipos[b])
        return BodyState([self.cfg.block.name], pos[None], quat[None], v_com[None],
                         w_world[None])

    def tip_position(self) -> np.ndarray:
        """World position of the pusher tip (end of the cylinder along the link's z)."""
        d, b = self.data, self.tool_body
        with self._lock:
            mujoco.mj_kinematics(self.model, d)  # after mj_step2 the poses are one step old
        return d.xpos[b] + d.xmat[b].reshape(3, 3) @ np.array([0, 0, self.cfg.robot.tool.length])

    def set_arm_q(self, q) -> None:
        """Teleport the arm to rest at joints ``q`` (7,), its target there too (captures)."""
        q = np.asarray(q, np.float64)
        if q.shape != (DOF,) or not np.isfinite(q).all():
            raise CommandError(f"arm q: need {DOF} finite joint angles, got {q.shape}")
        with self._lock:
            self.data.qpos[self._q] = q
            self.data.qvel[self._v] = 0
            self._target = (q.copy(), np.zeros(DOF))
            mujoco.mj_forward(self.model, self.data)

    def set_block_pose(self, pos, yaw: float) -> None:
        """Teleport the block to rest on the table at ``pos`` (x, y) with heading ``yaw`` rad."""
        with self._lock:
            a, v = self._bq, self._bv
            self.data.qpos[a:a + 3] = [pos[0], pos[1], 0.0]
            self.data.qpos[a + 3:a + 7] = quat_from_yaw(yaw)
            self.data.qvel[v:v + 6] = 0
            mujoco.mj_forward(self.model, self.data)
