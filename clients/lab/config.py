"""The lab's configuration: its own YAML schema, validated, with CLI-style overrides.

Its schema and geometry are written apart from the twin's scene loader on purpose:
the lab is the "real world" and must not share a modelling mistake with the twin.
Only the generic field reader (``realissim.protocol.strict``) is shared.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from realissim.protocol.limits import DOF, Q_MAX, Q_MIN
from realissim.protocol.strict import Fields, yaml_error

from .optics import scale_intrinsics

DEFAULT_CONFIG = "pusht_lab.yaml"
RENDERERS = ("opengl", "warp", "auto")  # auto: OpenGL where it starts, else warp


class LabConfigError(ValueError):
    """A lab configuration that is malformed; the message names the offending field."""


# ---------------------------------------------------------------- a strict reader
def _fields(d: Any, path: str) -> Fields:
    """The shared strict reader, raising LabConfigError; every string must be non-empty."""
    return Fields(d, path, LabConfigError, root="config", nonempty=True)


# ---------------------------------------------------------------- the schema
@dataclass(frozen=True)
class PhysicsCfg:
    """Simulation settings of the lab world."""

    timestep: float = 0.001
    integrator: str = "euler"
    cone: str = "elliptic"
    iterations: int = 60
    impratio: float = 1.0


@dataclass(frozen=True)
class TableCfg:
    """The table top: a box whose upper face is z = 0."""

    center: tuple[float, float] = (0.4, 0.0)
    size: tuple[float, float] = (1.3, 1.3)
    thickness: float = 0.04
    friction: float = 0.42
    color: tuple[float, float, float] = (0.6, 0.56, 0.49)
    grain: float = 0.06


@dataclass(frozen=True)
class BlockCfg:
    """The T-block: bar over stem, origin at the bar's lower-edge centre on the table."""

    name: str = "tblock"
    bar: tuple[float, float] = (0.20, 0.05)
    stem: tuple[float, float] = (0.05, 0.15)
    height: float = 0.025
    mass: float = 0.30
    friction: float = 0.45
    color: tuple[float, float, float] = (0.76, 0.24, 0.19)
    specular: float = 0.25
    init_xy: tuple[float, float] = (0.55, 0.0)
    init_yaw_deg: float = 0.0


@dataclass(frozen=True)
class ToolCfg:
    """The pusher: a cylinder along the link's z axis starting at its origin."""

    link: str = "panda_hand"
    radius: float = 0.012
    length: float = 0.10
    friction: float = 0.35
    color: tuple[float, float, float] = (0.25, 0.25, 0.27)


@dataclass(frozen=True)
class RobotCfg:
    """The Franka: start pose, joint impedance controller, tool."""

    q_init: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    armature: float = 0.1
    joint_friction: float = 0.05
    max_target_jump: float = 0.2
    color: tuple[float, float, float] = (0.93, 0.93, 0.92)
    tool: ToolCfg = field(default_factory=ToolCfg)


@dataclass(frozen=True)
class LightCfg:
    """A spot light aimed at a point."""

    pos: np.ndarray
    target: np.ndarray
    diffuse: float = 0.6
    specular: float = 0.2
    castshadow: bool = True
    cutoff_deg: float = 45.0


@dataclass(frozen=True)
class RenderCfg:
    """Renderer settings (shadow_size and msaa: OpenGL; device and supersample: warp)."""

    fps: float = 30.0
    shadows: bool = True
    shadow_size: int = 2048
    msaa: int = 4
    backend: str = "opengl"
    device: str = "auto"  # warp: auto (CUDA if present), cpu, cuda or cuda:N
    supersample: int = 1  # warp: samples per pixel per axis (2: 4 rays a pixel)


@dataclass(frozen=True)
class CameraCal:
    """A real camera's true calibration: size, OpenCV K, camera-to-world pose (OpenCV axes)."""

    name: str
    width: int
    height: int
    K: np.ndarray
    T_world_cam: np.ndarray

    def resized(self, width: int, height: int) -> CameraCal:
        """The same camera delivering ``width`` x ``height`` images (K rescaled)."""
        if width == self.width and height == self.height:
            return self
        K = scale_intrinsics(self.K, width / self.width, height / self.height)
        return replace(self, width=width, height=height, K=K)


@dataclass(frozen=True)
class PublishCfg:
    """Rates of the lab's non-image messages."""

    truth_period: float = 0.01
    info_period: float = 1.0
    state_period: float = 0.001


@dataclass(frozen=True)
class GapCfg:
    """Sim-to-real gap knobs: how the lab differs from what the twin believes."""

    block_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # dx, dy (m), dyaw (deg)
    friction_scale: float = 1.0
    mass_scale: float = 1.0
    pixel_noise: float = 0.0
    frame_latency: float = 0.0
    light_scale: float = 1.0
    seed: int = 0


@dataclass(frozen=True)
class LabConfig:
    """The whole lab, validated."""

    name: str
    physics: PhysicsCfg
    table: TableCfg
    block: BlockCfg
    robot: RobotCfg
    lights: tuple[LightCfg, ...]
    ambient: float
    render: RenderCfg
    cameras: tuple[CameraCal, ...]
    publish: PublishCfg
    gap: GapCfg

    def camera(self, name: str) -> CameraCal:
        """The camera called ``name``; KeyError lists the known ones."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no lab camera {name!r} (cameras: {[c.name for c in self.cameras]})")

    def with_overrides(self, *, width: int | None = None, height: int | None = None,
                       fps: float | None = None, cameras: list[str] | None = None,
                       shadows: bool | None = None, renderer: str | None = None,
                       render_device: str | None = None, **gap: Any) -> LabConfig:
        """A copy with render settings, camera subset and gap knobs replaced (None = keep)."""
        cams = self.cameras
        if cameras is not None:
            cams = tuple(self.camera(n) for n in cameras)
            if not cams:
                raise LabConfigError("cameras: at least one camera is needed")
        if width is not None or height is not None:
            for v, what in ((width, "width"), (height, "height")):
                if v is not None and (not isinstance(v, int) or v < 8 or v > 4096):
                    raise LabConfigError(f"{what}: must be an integer in [8, 4096], got {v!r}")
            cams = tuple(c.resized(width or c.width, height or c.height) for c in cams)
        render = self.render
        if fps is not None:
            if not (isinstance(fps, int | float) and 0 < fps <= 1000):
                raise LabConfigError(f"fps: must be in (0, 1000], got {fps!r}")
            render = replace(render, fps=float(fps))
        if shadows is not None:
            render = replace(render, shadows=bool(shadows))
        if renderer is not None:
            render = replace(render, backend=_check_backend(renderer, "renderer"))
        if render_device is not None:
            render = replace(render, device=_check_device(render_device, "render device"))
        g = {k: v for k, v in gap.items() if v is not None}
        unknown = set(g) - set(GapCfg.__dataclass_fields__)
        if unknown:
            raise LabConfigError(f"gap: unknown knob(s) {sorted(unknown)}")
        new_gap = _check_gap(replace(self.gap, **g)) if g else self.gap
        return replace(self, cameras=cams, render=render, gap=new_gap)


# ---------------------------------------------------------------- parsing
def _rgb(f: Fields, key: str, default: Any) -> tuple[float, float, float]:
    c = f.vec(key, 3, default)
    if np.any(c < 0) or np.any(c > 1):
        raise LabConfigError(f"{f.name(key)}: colour components must lie in [0, 1]")
    return tuple(float(x) for x in c)


def _pair(f: Fields, key: str, default: Any = ..., positive: bool = False
          ) -> tuple[float, float]:
    v = f.vec(key, 2, default)
    if positive and np.any(v <= 0):
        raise LabConfigError(f"{f.name(key)}: values must be > 0")
    return float(v[0]), float(v[1])


def _rotation_ok(T: np.ndarray, where: str) -> np.ndarray:
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise LabConfigError(f"{where}: rotation part is not a proper orthonormal matrix")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise LabConfigError(f"{where}: last row must be [0, 0, 0, 1]")
    # snap to the nearest rotation so downstream maths sees an exact one
    u, _, vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = u @ vt
    return T


def _camera(f: Fields) -> CameraCal:
    name = f.str("name")
    w, h = f.int("width", lo=1), f.int("height", lo=1)
    k = f.vec("intrinsics", 4)
    if k[0] <= 0 or k[1] <= 0:
        raise LabConfigError(f"{f.path}.intrinsics: fx and fy must be > 0")
    K = np.array([[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]])
    T = _rotation_ok(f.vec("T_world_cam", (4, 4)), f"{f.path}.T_world_cam")
    f.done()
    return CameraCal(name, w, h, K, T)


def _check_backend(v: Any, where: str) -> str:
    if v not in RENDERERS:
        raise LabConfigError(f"{where}: must be one of {list(RENDERERS)}, got {v!r}")
    return v


def _check_device(v: Any, where: str) -> str:
    ok = isinstance(v, str) and (v in ("auto", "cpu", "cuda")
                                 or (v.startswith("cuda:") and v[5:].isdigit()))
    if not ok:
        raise LabConfigError(f"{where}: must be auto, cpu, cuda or cuda:N, got {v!r}")
    return v


def _check_gap(g: GapCfg) -> GapCfg:
    for name in ("friction_scale", "mass_scale", "light_scale"):
        v = getattr(g, name)
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise LabConfigError(f"gap.{name}: must be a positive number, got {v!r}")
    if not (math.isfinite(g.pixel_noise) and g.pixel_noise >= 0):
        raise LabConfigError(f"gap.pixel_noise: must be >= 0, got {g.pixel_noise!r}")
    if not (math.isfinite(g.frame_latency) and 0 <= g.frame_latency <= 10):
        raise LabConfigError(f"gap.frame_latency: must be in [0, 10] s, got {g.frame_latency!r}")
    off = np.asarray(g.block_offset, np.float64)
    if off.shape != (3,) or not np.all(np.isfinite(off)):
        raise LabConfigError(f"gap.block_offset: must be [dx, dy, dyaw_deg], "
                             f"got {g.block_offset!r}")
    if np.hypot(off[0], off[1]) > 0.5:
        raise LabConfigError("gap.block_offset: the block would leave the workspace (> 0.5 m)")
    return replace(g, block_offset=tuple(float(x) for x in off))


def parse_config(text: str, source: str = "lab config") -> LabConfig:
    """Parse and validate lab YAML text; LabConfigError names the bad field."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise LabConfigError(yaml_error(source, e)) from None
    top = _fields(data, "")
    name = top.str("name", "lab")

    p = top.sub("physics", {})
    physics = PhysicsCfg(timestep=p.num("timestep", 0.001, above=0, hi=0.01),
                         integrator=p.str("integrator", "euler",
                                          choices=("euler", "implicitfast", "implicit", "rk4")),
                         cone=p.str("cone", "elliptic", choices=("elliptic", "pyramidal")),
                         iterations=p.int("iterations", 60, lo=1),
                         impratio=p.num("impratio", 1.0, lo=1.0))
    p.done()

    t = top.sub("table", {})
    table = TableCfg(center=_pair(t, "center", [0.4, 0.0]),
                     size=_pair(t, "size", [1.3, 1.3], positive=True),
                     thickness=t.num("thickness", 0.04, above=0),
                     friction=t.num("friction", 0.42, above=0),
                     color=_rgb(t, "color", [0.6, 0.56, 0.49]),
                     grain=t.num("grain", 0.06, lo=0, hi=1))
    t.done()

    b = top.sub("block")
    pose = b.sub("init_pose", {})
    block = BlockCfg(name=b.str("name", "tblock"), bar=_pair(b, "bar", positive=True),
                     stem=_pair(b, "stem", positive=True), height=b.num("height", above=0),
                     mass=b.num("mass", above=0), friction=b.num("friction", above=0),
                     color=_rgb(b, "color", [0.76, 0.24, 0.19]),
                     specular=b.num("specular", 0.25, lo=0, hi=1),
                     init_xy=_pair(pose, "pos", [0.55, 0.0]),
                     init_yaw_deg=pose.num("yaw_deg", 0.0))
    pose.done()
    b.done()
    if block.stem[0] > block.bar[0]:
        raise LabConfigError("block: the stem is wider than the bar; that is not a T")

    r = top.sub("robot")
    q_init = r.vec("q_init", DOF)
    if np.any(q_init < Q_MIN) or np.any(q_init > Q_MAX):
        raise LabConfigError("robot.q_init: outside the Franka joint limits")
    tl = r.sub("tool", {})
    tool = ToolCfg(link=tl.str("link", "panda_hand"), radius=tl.num("radius", 0.012, above=0),
                   length=tl.num("length", 0.10, above=0),
                   friction=tl.num("friction", 0.35, above=0),
                   color=_rgb(tl, "color", [0.25, 0.25, 0.27]))
    tl.done()
    robot = RobotCfg(q_init=q_init, stiffness=r.vec("stiffness", DOF, lo=0),
                     damping=r.vec("damping", DOF, lo=0), armature=r.num("armature", 0.1, lo=0),
                     joint_friction=r.num("joint_friction", 0.05, lo=0),
                     max_target_jump=r.num("max_target_jump", 0.2, above=0),
                     color=_rgb(r, "color", [0.93, 0.93, 0.92]), tool=tool)
    r.done()

    lights = []
    raw_lights = top.get("lights", [])
    if not isinstance(raw_lights, list) or not raw_lights:
        raise LabConfigError("lights: must be a non-empty list")
    for i, ld in enumerate(raw_lights):
        lf = _fields(ld, f"lights[{i}]")
        light = LightCfg(pos=lf.vec("pos", 3), target=lf.vec("target", 3),
                         diffuse=lf.num("diffuse", 0.6, lo=0, hi=1),
                         specular=lf.num("specular", 0.2, lo=0, hi=1),
                         castshadow=lf.bool("castshadow", True),
                         cutoff_deg=lf.num("cutoff_deg", 45.0, above=0, hi=90))
        if np.linalg.norm(light.target - light.pos) < 1e-6:
            raise LabConfigError(f"lights[{i}]: pos and target coincide")
        lf.done()
        lights.append(light)
    ambient = top.num("ambient", 0.22, lo=0, hi=1)

    rd = top.sub("render", {})
    render = RenderCfg(fps=rd.num("fps", 30.0, above=0, hi=1000),
                       shadows=rd.bool("shadows", True),
                       shadow_size=rd.int("shadow_size", 2048, lo=64),
                       msaa=rd.int("msaa", 4, lo=0),
                       backend=rd.str("backend", "opengl", choices=RENDERERS),
                       device=_check_device(rd.str("device", "auto"), "render.device"),
                       supersample=rd.int("supersample", 1, lo=1, hi=4))
    rd.done()

    raw_cams = top.get("cameras")
    if not isinstance(raw_cams, list) or not raw_cams:
        raise LabConfigError("cameras: must be a non-empty list")
    cams = tuple(_camera(_fields(c, f"cameras[{i}]")) for i, c in enumerate(raw_cams))
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise LabConfigError(f"cameras: duplicate names in {names}")

    pb = top.sub("publish", {})
    publish = PublishCfg(truth_period=pb.num("truth_period", 0.01, above=0),
                         info_period=pb.num("info_period", 1.0, above=0),
                         state_period=pb.num("state_period", 0.001, above=0))
    pb.done()

    g = top.sub("gap", {})
    gap = GapCfg(block_offset=tuple(g.vec("block_offset", 3, [0.0, 0.0, 0.0])),
                 friction_scale=g.num("friction_scale", 1.0), mass_scale=g.num("mass_scale", 1.0),
                 pixel_noise=g.num("pixel_noise", 0.0), frame_latency=g.num("frame_latency", 0.0),
                 light_scale=g.num("light_scale", 1.0), seed=g.int("seed", 0, lo=0))
    g.done()
    top.done()
    return LabConfig(name, physics, table, block, robot, tuple(lights), ambient, render, cams,
                     publish, _check_gap(gap))


def load_config(path: str | Path | None = None) -> LabConfig:
    """Load a lab config file, or the shipped one by name (default ``pusht_lab.yaml``)."""
    if path is None or str(path) in (DEFAULT_CONFIG, "pusht_lab", "pusht"):
        text = resources.files(__package__).joinpath(DEFAULT_CONFIG).read_text()
        return parse_config(text, DEFAULT_CONFIG)
    p = Path(path)
    if not p.is_file():
        raise LabConfigError(f"lab config {str(path)!r}: no such file")
    return parse_config(p.read_text(), str(p))
