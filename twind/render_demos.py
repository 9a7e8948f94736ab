"""``twind render-demos``: training images of image policies, rendered from recorded states.

    twind render-demos --demos DIR --camera wrist --size 96x96 [--cache-dir DIR]

The paper records states, not images: the twin re-renders every demo from its own
states with its own renderer (the Gaussian rasterizer, ``batch`` states per call) at
the camera's publish rate and phase, as the daemon's ``render/<cam>`` would have
shown them; each state is paired with the newest render not after it. The result is
cached on disk under a name keyed by (demos hash, camera, size), so a second training
run reads it back. This is a daemon subcommand (the trainer calls it as a subprocess)
because clients may not import the twin: the renderer, its Gaussians and the physics
model stay on this side, and the trainer stays a thin client.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

# realissim.policy.cfm (and torch) load only when the subcommand runs: `twind serve`
# builds the same parser and must not pay for them


def render_phase(scene, name: str) -> tuple[int, int]:
    """(every, phase) in ticks of the daemon's renders of camera ``name`` (``renders.py``)."""
    cams = [c for c in scene.cameras if not c.real and c.rate > 0]
    rate = scene.physics.rate
    for k, c in enumerate(cams):
        if c.name == name:
            every = max(1, round(rate / c.rate))
            return every, k % every
    c = next(c for c in scene.cameras if c.name == name)  # a real camera seen virtually
    return max(1, round(rate / max(c.rate, 1e-9))), 0


def render_recording(rec, camera: str, size: tuple[int, int], device: str = "cpu",
                     batch: int = 16, model=None, renderer=None):
    """The images (``DemoImages``) of camera ``camera`` a recording's states would have
    shown, at ``size``."""
    from realissim.policy.cfm.images import DemoImages, newest_at_or_before, resize

    from .batch_views import BatchCameraRenderer, find_camera
    from .core import build, make_state
    from .scene import parse_scene

    scene = parse_scene(rec.scene_yaml)
    cam = find_camera(scene, camera)
    model = model or build(scene)
    every, phase = render_phase(scene, camera)
    pick = np.nonzero(rec.seq % every == phase)[0]
    if not len(pick):
        pick = np.array([0])
    order = [rec.body_names.index(n) for n in model.body_names]
    renderer = renderer or BatchCameraRenderer(scene, model.mjm, model.idx, cam, batch, device)
    st = make_state(model, renderer.nworld)
    out = np.empty((len(pick), *size, 3), np.uint8)
    for s0 in range(0, len(pick), renderer.nworld):
        rows = pick[s0:s0 + renderer.nworld]
        for w in range(renderer.nworld):
            i = rows[min(w, len(rows) - 1)]  # a short last batch repeats its last state
            st.reset_world(w, q=rec.q[i], body_pos=rec.body_pos[i][order],
                           body_quat=rec.body_quat[i][order])
        o = st.observe()
        out[s0:s0 + len(rows)] = resize(renderer.render(o.link_pos, o.link_quat)[:len(rows)],
                                        size)
    return DemoImages(out, newest_at_or_before(rec.t[pick], rec.t))


def render_demos(folder: str | Path, camera: str, size: tuple[int, int],
                 cache_dir: str | Path | None = None, device: str = "cpu", batch: int = 16,
                 log=None) -> tuple[Path, bool]:
    """Render (or find cached) every recording in ``folder``; (cache file, was cached)."""
    from realissim.policy.cfm.images import (
        cache_path,
        default_cache_dir,
        demos_hash,
        load_cache,
        save_cache,
    )
    from realissim.protocol.recording import load_recording

    from .batch_views import BatchCameraRenderer, find_camera
    from .core import build
    from .scene import parse_scene

    paths = sorted(Path(folder).glob("*.mcap"))
    if not paths:
        raise FileNotFoundError(f"{folder}: no *.mcap recordings")
    digest = demos_hash(paths)
    out = cache_path(cache_dir or default_cache_dir(), digest, camera, size)
    if out.exists():
        try:
            meta, _ = load_cache(out)
            if meta.get("demos_hash") == digest:
                return out, True
        except ValueError:
            pass  # a torn cache is rendered again
    demos, models = {}, {}
    t0 = time.perf_counter()
    for p in paths:
        rec = load_recording(p)
        if len(rec) < 1:
            continue
        if rec.scene_hash not in models:  # one model and renderer per scene
            scene = parse_scene(rec.scene_yaml)
            m = build(scene)
            models[rec.scene_hash] = (m, BatchCameraRenderer(
                scene, m.mjm, m.idx, find_camera(scene, camera), batch, device))
        m, r = models[rec.scene_hash]
        demos[p.name] = render_recording(rec, camera, size, device, batch, m, r)
        if log is not None:
            log(f"{p.name}: {len(demos[p.name].images)} renders of {len(rec)} states")
    meta = {"demos_hash": digest, "camera": camera, "size": list(size), "device": device,
            "render_s": time.perf_counter() - t0}
    return save_cache(out, meta, demos), False


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``render-demos`` subcommand."""
    r = sub.add_parser("render-demos", help="render recorded demos' states for image policies",
                       description=__doc__.split("\n")[0])
    r.add_argument("--demos", required=True, help="folder of MCAP recordings")
    r.add_argument("--camera", required=True, help="a camera of the recordings' scene")
    r.add_argument("--size", default="96x96", help="WIDTHxHEIGHT the policy sees (96x96)")
    r.add_argument("--cache-dir", default=None,
                   help="where the cache lives (default $XDG_CACHE_HOME/realissim)")
    r.add_argument("--device", default="cpu", help="warp device of the rasterizer")
    r.add_argument("--batch", type=int, default=16, help="states per rasterizer call")
    r.set_defaults(fn=cmd_render_demos)
    return r


def cmd_render_demos(args) -> int:
    """Print {"cache": path, "cached": bool} as JSON on stdout."""
    from realissim.policy.cfm.images import parse_size

    from .scene import SceneError

    try:
        size = parse_size(args.size)
        if args.batch < 1:
            raise ValueError("--batch must be >= 1")
        path, cached = render_demos(args.demos, args.camera, size, args.cache_dir,
                                    args.device, args.batch,
                                    log=lambda m: print(m, file=sys.stderr))
    except (FileNotFoundError, ValueError, SceneError) as e:
        print(f"twind render-demos: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"cache": str(path), "cached": cached}))
    return 0
