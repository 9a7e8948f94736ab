"""``twind scene build CAPTURE --out DIR``: scene-file ground and bodies from a capture."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``scene`` subcommand (``scene build``)."""
    sc = sub.add_parser("scene", help="build scene entries from calibrated views")
    ssub = sc.add_subparsers(dest="scene_cmd", required=True)
    b = ssub.add_parser("build", help="ground plane and sphere bodies from a capture folder",
                        description="Fit the ground and carve each masked object's visual "
                        "hull into spheres; write DIR/scene.yaml (the base scene with this "
                        "ground and these bodies) and DIR/entries.yaml (just those sections).")
    b.add_argument("capture", help="capture folder (capture.yaml + one npz per view)")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--base", default="pusht", help="scene the robot, cameras and correction "
                   "come from (file or shipped name; default pusht)")
    b.add_argument("--ground", choices=("auto", "fit", "calibration"), default="auto")
    b.add_argument("--voxel", type=float, default=0.001, help="carving voxel, m (default 1 mm)")
    b.add_argument("--depth-margin", type=float, default=0.0005,
                   help="depth noise tolerated before a voxel counts as seen empty, m")
    b.add_argument("--density", type=float, default=700.0, help="kg/m^3 (default 700)")
    b.add_argument("--min-radius", type=float, default=0.002, help="smallest sphere, m")
    b.add_argument("--max-spheres", type=int, default=400)
    b.add_argument("--object", action="append", default=[], help="only these objects")
    b.set_defaults(fn=cmd_build)
    return sc


def cmd_build(args) -> int:
    """Run the build; exit 2 with a clear message on bad input."""
    from ..scene import SceneError, load_scene, parse_scene
    from .build import BuildOptions, build_scene, merged_scene
    from .capture import CaptureError, load_capture

    try:
        if (min(args.voxel, args.density, args.min_radius) <= 0 or args.depth_margin < 0
                or args.max_spheres < 1):
            raise CaptureError("--voxel, --density, --min-radius must be > 0, --depth-margin "
                               ">= 0 and --max-spheres >= 1")
        base = load_scene(args.base)
        cap = load_capture(args.capture)
        res = build_scene(cap, BuildOptions(ground=args.ground, voxel=args.voxel,
                                            density=args.density, depth_margin=args.depth_margin,
                                            min_radius=args.min_radius,
                                            max_spheres=args.max_spheres,
                                            objects=list(args.object)))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        scene = merged_scene(yaml.safe_load(base.source), res)
        text = yaml.safe_dump(scene, sort_keys=False, default_flow_style=None)
        parse_scene(text, str(out / "scene.yaml"), out)  # what we write must load
        (out / "scene.yaml").write_text(text)
        (out / "entries.yaml").write_text(yaml.safe_dump(res.scene_entries(), sort_keys=False,
                                                         default_flow_style=None))
    except (CaptureError, SceneError, OSError) as e:
        print(f"twind scene build: error: {e}", file=sys.stderr)
        return 2
    for b in res.bodies:
        print(f"{b.name}: {len(b.spheres)} spheres, mass {b.mass:.3f} kg")
    print(f"wrote {out / 'scene.yaml'} and {out / 'entries.yaml'}")
    return 0
