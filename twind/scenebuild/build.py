"""The whole build of a capture: ground, then one sphere body per masked object."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from .bodies import BuiltBody, build_body, mean_color
from .capture import Capture, CaptureError
from .ground import Ground, fit_ground, ground_from_calibration
from .hull import carve, pack_spheres

log = logging.getLogger("realissim.scenebuild")


@dataclass
class BuildOptions:
    """Settings of a build; lengths in metres, density in kg/m^3."""

    ground: str = "auto"  # "fit" (RANSAC on depth), "calibration" (z = 0) or "auto"
    voxel: float = 0.001
    depth_margin: float = 0.0005  # depth noise a surface may show (raise for noisy sensors)
    reach: float = 0.5  # voxels a sphere may pass the hull's face
    min_radius: float = 0.002
    coverage: float = 0.98
    max_spheres: int = 400
    density: float = 700.0
    planar: bool = True
    objects: list[str] = field(default_factory=list)  # empty: every masked object


@dataclass
class BuildResult:
    """What a build found: the ground and the bodies."""

    ground: Ground
    bodies: list[BuiltBody]

    def scene_entries(self) -> dict:
        """``ground`` and ``bodies`` sections of a scene file."""
        g = self.ground
        return {"ground": {"z": round(g.z, 5), "center": g.center.round(4).tolist(),
                           "size": g.half_size.round(4).tolist()},
                "bodies": [b.entry() for b in self.bodies]}


def build_scene(capture: Capture, opts: BuildOptions | None = None) -> BuildResult:
    """Ground and bodies of a capture."""
    opts = opts or BuildOptions()
    capture.check()
    if opts.ground not in ("auto", "fit", "calibration"):
        raise CaptureError(f"ground: one of auto, fit, calibration, got {opts.ground!r}")
    use_fit = opts.ground == "fit" or (opts.ground == "auto" and capture.has_depth)
    ground = fit_ground(capture) if use_fit else ground_from_calibration(capture)
    log.info("ground: z %.4f m, tilt %.3f deg, centre %s, half size %s", ground.z,
             ground.tilt_deg, ground.center.round(3), ground.half_size.round(3))
    names = opts.objects or capture.objects
    bodies = []
    for name in names:
        hull = carve(capture, name, ground, opts.voxel, depth_margin=opts.depth_margin)
        c, r = pack_spheres(hull, opts.min_radius, opts.coverage, opts.max_spheres,
                            opts.reach)
        b = build_body(name, hull, c, r, ground, opts.density, mean_color(capture, name),
                       opts.planar)
        log.info("%s: hull %.1f cm^3, %d spheres (radii %.1f..%.1f mm), mass %.3f kg", name,
                 hull.volume * 1e6, len(c), r.min() * 1e3, r.max() * 1e3, b.mass)
        bodies.append(b)
    return BuildResult(ground, bodies)


def merged_scene(base: dict, result: BuildResult) -> dict:
    """A scene mapping: ``base`` with its ground extent/height and bodies from the build
    (the base's ground colour and friction, and everything else, kept)."""
    out = dict(base)
    e = result.scene_entries()
    ground = dict(base.get("ground") or {})
    ground.update(e["ground"])
    out["ground"] = ground
    out["bodies"] = e["bodies"]
    return out



