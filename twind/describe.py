"""The daemon's scene as the protocol's ``SceneDescription`` (served, recorded, drawn)."""

from __future__ import annotations

from typing import Any

import numpy as np

from realissim.protocol.limits import JOINT_NAMES, Q_MAX, Q_MIN
from realissim.protocol.messages import BodyPose
from realissim.protocol.scene import (
    BodyDescription,
    CameraDescription,
    GroundDescription,
    RobotDescription,
    SceneDescription,
    ToolDescription,
)

from .scene import Pose, Scene


def _pose(p: Pose) -> BodyPose:
    return BodyPose(np.asarray(p.pos, np.float64).copy(), np.asarray(p.quat, np.float64).copy())


def describe_scene(scene: Scene, model: Any = None) -> SceneDescription:
    """Build the scene description of ``scene`` (``model``: reserved for model-derived data)."""
    rb = scene.robot
    return SceneDescription(
        name=scene.name, hash=scene.hash, scene_yaml=scene.source,
        rate=float(scene.physics.rate), substeps=int(scene.physics.substeps),
        bodies=[BodyDescription(
            name=b.name, spheres=np.asarray(b.spheres, np.float64).copy(),
            radius=float(b.radius), mass=float(b.mass),
            color=np.asarray(b.color, np.float64).copy(), init=_pose(b.init),
            goal=None if b.goal is None else _pose(b.goal),
            com=np.asarray(b.com, np.float64).copy(), shape=dict(b.shape),
            visual_forces=bool(b.visual_forces),
            radii=np.asarray(b.radii, np.float64).copy()) for b in scene.bodies],
        cameras=[CameraDescription(
            name=c.name, real=bool(c.real), width=int(c.width), height=int(c.height),
            K=np.asarray(c.K, np.float64).copy(), T=np.asarray(c.T, np.float64).copy(),
            attach=c.attach, rate=float(c.rate)) for c in scene.cameras],
        robot=RobotDescription(
            model=rb.model, q_init=np.asarray(rb.q_init, np.float64).copy(), base=_pose(rb.base),
            tool=ToolDescription(rb.tool.link, float(rb.tool.radius), float(rb.tool.length),
                                 float(rb.tool.offset)),
            joints=JOINT_NAMES, q_min=Q_MIN.copy(), q_max=Q_MAX.copy(),
            color=np.asarray(rb.color, np.float64).copy()),
        ground=GroundDescription(float(scene.ground.z),
                                 np.asarray(scene.ground.size, np.float64).copy(),
                                 np.asarray(scene.ground.color, np.float64).copy(),
                                 np.asarray(scene.ground.center, np.float64).copy()))
