"""``twind scene build CAPTURE --out DIR``: scene-file ground and bodies from a capture;
``twind scene appearance CAPTURE --scene S --out DIR``: Gaussians fitted to its views."""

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
    b.add_argument("--appearance", action="store_true", help="then fit the built scene's "
                   "Gaussians to the views, as 'twind scene appearance' (into DIR)")
    b.add_argument("--holdout", action="append", default=[],
                   help="with --appearance: a view left out of the fit, only reported")
    b.add_argument("--iters", type=int, default=300, help="with --appearance: iterations")
    b.set_defaults(fn=cmd_build)
    a = ssub.add_parser("appearance", help="fit the scene's Gaussians to a capture's views",
                        description="Optimise the Gaussians of the masked bodies, the table, "
                        "the robot links and a background sphere against the capture's views "
                        "(the scene posed as captured); write DIR/appearance/<scene>.npz, "
                        "DIR/scene.yaml (the scene naming it) and a report in "
                        "DIR/appearance_report (PNG per view, psnr.yaml, appearance.rrd).")
    a.add_argument("capture", help="capture folder (capture.yaml + one npz per view)")
    a.add_argument("--scene", required=True, help="the built (or a shipped) scene, posed as "
                   "in the capture (its bodies' init poses)")
    a.add_argument("--out", required=True, help="output folder")
    a.add_argument("--holdout", action="append", default=[],
                   help="a view to leave out of the fit and only report (repeatable)")
    a.add_argument("--iters", type=int, default=300)
    a.add_argument("--robot-q", type=float, nargs=7, default=None, metavar="Q",
                   help="the arm's joint angles in the capture (default: the scene's q_init)")
    a.add_argument("--ssim-weight", type=float, default=0.2)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    a.add_argument("--quiet", action="store_true", help="no progress bar")
    a.set_defaults(fn=cmd_appearance)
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
    if args.appearance:
        from .appearance import AppearanceOptions

        return _appearance(cap, out / "scene.yaml", out, AppearanceOptions(
            iters=args.iters, holdout=list(args.holdout)), "twind scene build")
    return 0


def cmd_appearance(args) -> int:
    """Run the fit and write the files; exit 2 with a clear message on bad input."""
    from .appearance import AppearanceOptions
    from .capture import CaptureError, load_capture

    try:
        cap = load_capture(args.capture)
    except CaptureError as e:
        print(f"twind scene appearance: error: {e}", file=sys.stderr)
        return 2
    return _appearance(cap, args.scene, Path(args.out), AppearanceOptions(
        iters=args.iters, holdout=list(args.holdout), robot_q=args.robot_q,
        ssim_weight=args.ssim_weight, seed=args.seed, progress=not args.quiet,
        device=args.device), "twind scene appearance")


def _appearance(cap, scene_path, out: Path, opts, who: str) -> int:
    """Fit, write the appearance file, the scene naming it and the report; 2 on bad input."""
    import re

    from ..render.gaussians import save_appearance
    from ..scene import SceneError, load_scene, parse_scene
    from .appearance import fit_appearance
    from .appearance_report import write_report
    from .capture import CaptureError

    try:
        scene = load_scene(scene_path)
        fit = fit_appearance(cap, scene, opts)
        rel = f"appearance/{re.sub(r'[^A-Za-z0-9_.-]', '_', scene.name)}.npz"
        save_appearance(fit.parts, out / rel)
        d = yaml.safe_load(scene.source)
        d["appearance"] = rel
        text = yaml.safe_dump(d, sort_keys=False, default_flow_style=None)
        parse_scene(text, str(out / "scene.yaml"), out)  # what we write must load
        (out / "scene.yaml").write_text(text)
        written = write_report(fit, out / "appearance_report")
    except (CaptureError, SceneError, OSError) as e:
        print(f"{who}: error: {e}", file=sys.stderr)
        return 2
    for n in fit.views:
        role = "held-out" if n in fit.holdout else "train"
        print(f"{n} ({role}): PSNR {fit.psnr_before[n]:.2f} -> {fit.psnr_after[n]:.2f} dB")
    print(f"wrote {out / rel}, {out / 'scene.yaml'} and {len(written)} report files in "
          f"{out / 'appearance_report'}")
    return 0
