"""Build the twin's MuJoCo model from a Scene with MjSpec (one model for every backend)."""

from __future__ import annotations

import glob
import os
import site
import sys
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from realissim.protocol.limits import JOINT_NAMES, TAU_MAX

from ..scene import Scene

ARM_BODIES = [f"panda_link{i}" for i in range(0, 9)] + ["panda_hand", "panda_hand_tcp"]
TOOL_GEOM = "pusher"
# Contact groups: the arm never collides (the paper's twin only needs the tool
# to touch objects, and arm contacts would fight the position drives).
_CONTACT_WORLD = 1


@lru_cache(maxsize=1)
def panda_urdf() -> str:
    """Path of example-robot-data's Panda URDF with primitive collision shapes.

    ``REALISSIM_PANDA_URDF`` overrides the search (machines without the package).
    """
    env = os.environ.get("REALISSIM_PANDA_URDF")
    if env:
        return env
    roots = [*site.getsitepackages(), site.getusersitepackages(), *sys.path]
    for root in roots:
        hits = glob.glob(os.path.join(root, "cmeel.prefix/share/example-robot-data/robots/"
                                      "panda_description/urdf/panda_collision.urdf"))
        if hits:
            return hits[0]
    try:
        import example_robot_data

        base = os.path.dirname(example_robot_data.getModelPath("panda_description/urdf/panda.urdf"))
        return os.path.join(base, "panda_description/urdf/panda_collision.urdf")
    except Exception as e:  # pragma: no cover - depends on the install
        raise FileNotFoundError(
            "Panda URDF not found: pip install example-robot-data-loaders") from e


@dataclass(frozen=True)
class ModelIndex:
    """Addresses inside the compiled model that the tick needs, resolved once."""

    body_ids: np.ndarray  # free bodies, scene order
    body_qpos: np.ndarray  # qpos address of each free joint
    body_qvel: np.ndarray  # qvel address of each free joint
    arm_qpos: np.ndarray  # (7,)
    arm_qvel: np.ndarray  # (7,)
    tool_geom: int
    tool_body: int
    link_ids: dict[str, int]


def build_spec(scene: Scene) -> mujoco.MjSpec:
    """MjSpec of the whole cell: ground, Franka with pusher, bodies of spheres (or boxes)."""
    spec = mujoco.MjSpec.from_file(panda_urdf())
    spec.compiler.fusestatic = False  # keep panda_hand as its own (welded) body
    spec.compiler.discardvisual = True
    ph = scene.physics
    spec.option.timestep = ph.dt
    spec.option.gravity = ph.gravity
    spec.option.integrator = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                              "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                              "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT}[ph.integrator]
    spec.option.cone = (mujoco.mjtCone.mjCONE_ELLIPTIC if ph.cone == "elliptic"
                        else mujoco.mjtCone.mjCONE_PYRAMIDAL)
    spec.option.iterations = ph.iterations

    # The fingers are replaced by the pusher tool: drop them and their joints.
    for name in ("panda_leftfinger", "panda_rightfinger"):
        b = spec.body(name)
        if b is not None:
            spec.delete(b)
    rb = scene.robot
    for g in spec.geoms:
        g.contype, g.conaffinity = 0, 0
    for name in ARM_BODIES:
        b = spec.body(name)
        if b is not None:
            b.gravcomp = 1.0 if rb.gravcomp else 0.0
            color = rb.link_colors.get(name, rb.color)
            for g in b.geoms:  # drawn by MuJoCo viewers; the twin's Gaussians read the scene
                g.rgba = [*color, 1.0]
    base = spec.body("panda_link0")
    base.pos, base.quat = rb.base.pos, rb.base.quat
    for j, name in enumerate(JOINT_NAMES):
        jt = spec.joint(name)
        jt.armature = rb.armature
        act = spec.add_actuator(name=f"drive{j + 1}", target=name,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(rb.kp[j]), kv=float(rb.kv[j]))
        act.forcelimited = True
        act.forcerange = [-TAU_MAX[j] * 3, TAU_MAX[j] * 3]
        act.ctrlrange = [float(jt.range[0]), float(jt.range[1])]
        act.ctrllimited = True

    tool = rb.tool
    link = spec.body(tool.link)
    if link is None:
        raise ValueError(f"robot.tool.link: no robot body named {tool.link!r}")
    link.add_geom(name=TOOL_GEOM, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=[tool.radius, tool.length / 2, 0],
                  pos=[0, 0, tool.offset + tool.length / 2], mass=tool.mass,
                  friction=[tool.friction, 0.005, 0.0001], contype=_CONTACT_WORLD,
                  conaffinity=_CONTACT_WORLD, condim=3, rgba=[*tool.color, 1.0])

    world = spec.worldbody
    world.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE,
                   size=[scene.ground.size[0], scene.ground.size[1], 0.05],
                   pos=[*scene.ground.center, scene.ground.z],
                   friction=[scene.ground.friction, 0.005, 0.0001], rgba=[*scene.ground.color, 1],
                   contype=_CONTACT_WORLD, conaffinity=_CONTACT_WORLD)
    for b in scene.bodies:
        body = world.add_body(name=b.name, pos=b.init.pos, quat=b.init.quat)
        body.add_freejoint(name=f"{b.name}_free")
        # Sphere masses in proportion to their volumes (all equal for one radius): inertia
        # about the centre of mass (an explicit one where the scene gives it) from point
        # masses plus each sphere's own.
        c = b.com
        m = b.mass * b.radii**3 / np.sum(b.radii**3)
        rel = b.spheres - c
        inertia = np.einsum("k,kij->ij", m, np.einsum("ki,ki->k", rel, rel)[:, None, None]
                            * np.eye(3) - rel[:, :, None] * rel[:, None, :])
        inertia += np.eye(3) * np.sum(0.4 * m * b.radii**2)
        body.explicitinertial = True
        body.mass = b.mass
        body.ipos = c
        body.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2],
                            inertia[0, 1], inertia[0, 2], inertia[1, 2]]
        friction = [b.friction, 0.005, 0.0001]
        if b.collision == "shape":
            # flat walls up to the top: a pusher running high meets the wall as it would the
            # real prism (one layer of spheres is rounded there and lets it ride over)
            h = b.height
            for k, (x0, y0, x1, y1) in enumerate(b.footprint()):
                body.add_geom(name=f"{b.name}_box{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                              size=[(x1 - x0) / 2, (y1 - y0) / 2, h / 2],
                              pos=[(x0 + x1) / 2, (y0 + y1) / 2, h / 2], friction=friction,
                              rgba=[*b.color, 1.0], contype=_CONTACT_WORLD,
                              conaffinity=_CONTACT_WORLD, condim=3, mass=0)
            continue
        for k, (s, rad) in enumerate(zip(b.spheres, b.radii)):
            body.add_geom(name=f"{b.name}_s{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                          size=[float(rad), 0, 0], pos=s, friction=friction,
                          rgba=[*b.color, 1.0], contype=_CONTACT_WORLD,
                          conaffinity=_CONTACT_WORLD, condim=3, mass=0)
    return spec


def build_model(scene: Scene) -> tuple[mujoco.MjModel, ModelIndex]:
    """Compile the scene and resolve the addresses the tick uses."""
    m = build_spec(scene).compile()
    ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b.name) for b in scene.bodies],
                   dtype=np.int64)
    jids = [m.body_jntadr[i] for i in ids]
    arm = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
    tool_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, TOOL_GEOM)
    links = {m.body(i).name: i for i in range(m.nbody) if m.body(i).name.startswith("panda_")}
    idx = ModelIndex(body_ids=ids,
                     body_qpos=np.array([m.jnt_qposadr[j] for j in jids], dtype=np.int64),
                     body_qvel=np.array([m.jnt_dofadr[j] for j in jids], dtype=np.int64),
                     arm_qpos=np.array([m.jnt_qposadr[j] for j in arm], dtype=np.int64),
                     arm_qvel=np.array([m.jnt_dofadr[j] for j in arm], dtype=np.int64),
                     tool_geom=tool_geom, tool_body=int(m.geom_bodyid[tool_geom]), link_ids=links)
    return m, idx
