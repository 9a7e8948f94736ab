"""``realissim-export``: recorded twin demonstrations to a LeRobot dataset.

    realissim-export --demos DIR --to lerobot OUT/ [--task TEXT] [--repo-id ID] [--include-failed]

Reads every ``*.mcap`` in DIR with the project's reader and writes OUT/ through the
``lerobot`` package's own writer (``LeRobotDataset.create`` / ``add_frame`` /
``save_episode``), so the format is whatever lerobot reads. Needs ``lerobot`` installed
(``pip install 'realissim[lerobot]'``); the project's own venv does not have it.

Each contiguous run of ticks of a recording is one episode; per tick:

* ``observation.state``: q, the twin's joints (7)
* ``observation.velocity``: qd (7)
* ``observation.environment_state``: every body's position and quaternion (w x y z), B x 7
* ``action``: q', the twin's desired joints at that tick (7)
* ``observation.images.<cam>`` (a recorded real camera) and ``observation.images.<cam>_render``
  (a recorded twin render): the frame logged nearest the tick, stored lossless (PNG)

Numbers are float32 (lerobot's convention); lerobot stamps frame k at k / fps, which is
checked against the recording's sim time. OUT/meta/realissim_sources.json maps each
episode to its recording and ticks. The dataset is written beside OUT and moved there only
once complete: a bad recording leaves no OUT behind.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from realissim.protocol.cli import add_common, entry
from realissim.protocol.limits import DOF, JOINT_NAMES
from realissim.protocol.recording import Recording, RecordingError, load_folder

log = logging.getLogger("realissim.export")

FORMATS = ("lerobot",)
ROBOT_TYPE = "franka_panda"
POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
RENDER_SUFFIX = "_render"
TIME_TOLERANCE_S = 1e-4  # lerobot's default tolerance_s
SOURCES_FILE = "meta/realissim_sources.json"
LEROBOT_HINT = ("the LeRobot export needs the lerobot package: pip install 'realissim[lerobot]' "
                "(it pins its own torch and torchvision; .ci/lerobot-venv builds such a venv)")


class ExportError(ValueError):
    """The demonstrations cannot be exported as asked (the message says why)."""


@dataclass(frozen=True)
class Episode:
    """Ticks [start, stop) of one recording, exported as one episode."""

    rec: Recording
    start: int
    stop: int


@dataclass(frozen=True)
class ExportPlan:
    """What will be written: the dataset's fps, features and episodes, all checked."""

    fps: int
    features: dict[str, dict[str, Any]]
    episodes: list[Episode]
    cameras: dict[str, tuple[str, str]]  # feature key -> ("frames" | "renders", camera name)
    scene_name: str
    scene_hash: str


def image_key(cam: str, render: bool) -> str:
    """The feature key of a real camera's frames or of the twin's render of a camera."""
    return f"observation.images.{cam}{RENDER_SUFFIX if render else ''}"


def _integer_fps(rec: Recording) -> int:
    fps = round(rec.rate)
    if fps < 1 or abs(rec.rate - fps) > 1e-9:
        raise ExportError(f"{rec.path}: the scene ticks at {rec.rate} Hz; a LeRobot dataset "
                          "needs a whole number of frames per second")
    return fps


def _camera_shapes(rec: Recording) -> dict[str, tuple[int, int, int]]:
    shapes = {}
    for kind, seqs in (("frames", rec.frames), ("renders", rec.renders)):
        for cam, fs in seqs.items():
            if len(fs):
                shapes[image_key(cam, kind == "renders")] = tuple(fs.image(0).shape)
    return shapes


def plan_export(recordings: Sequence[Recording], include_failed: bool = False) -> ExportPlan:
    """Check the recordings agree (scene, rate, bodies, cameras) and list the episodes."""
    kept = []
    for rec in recordings:
        if len(rec) == 0:
            log.warning("%s: no states, skipped", rec.path)
        elif rec.success is False and not include_failed:
            log.info("%s: a failed demo, skipped (--include-failed keeps it)", rec.path)
        else:
            kept.append(rec)
    if not kept:
        raise ExportError("no recording to export (empty, or only failed demos: "
                          "--include-failed keeps those)")
    first = kept[0]
    fps = _integer_fps(first)
    shapes = _camera_shapes(first)
    for rec in kept[1:]:
        if rec.scene_hash != first.scene_hash:
            raise ExportError(f"{rec.path}: scene {rec.scene.name!r} ({rec.scene_hash[:12]}) "
                              f"differs from {first.path.name}'s {first.scene.name!r} "
                              f"({first.scene_hash[:12]}); export one scene per dataset")
        if rec.body_names != first.body_names:
            raise ExportError(f"{rec.path}: bodies {rec.body_names} differ from "
                              f"{first.path.name}'s {first.body_names}")
        other = _camera_shapes(rec)
        if other != shapes:
            raise ExportError(f"{rec.path}: images {other} differ from {first.path.name}'s "
                              f"{shapes}; every episode of a dataset has the same cameras")
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (DOF,), "names": list(JOINT_NAMES)},
        "observation.velocity": {"dtype": "float32", "shape": (DOF,),
                                 "names": list(JOINT_NAMES)},
        "observation.environment_state": {
            "dtype": "float32", "shape": (7 * len(first.body_names),),
            "names": [f"{b}.{c}" for b in first.body_names for c in POSE_FIELDS]},
        "action": {"dtype": "float32", "shape": (DOF,), "names": list(JOINT_NAMES)},
    }
    cameras = {}
    for kind, seqs in (("frames", first.frames), ("renders", first.renders)):
        for cam in seqs:
            key = image_key(cam, kind == "renders")
            if key in shapes:
                features[key] = {"dtype": "image", "shape": shapes[key],
                                 "names": ["height", "width", "channels"]}
                cameras[key] = (kind, cam)
    episodes = [Episode(rec, r.start, r.stop) for rec in kept for r in rec.runs]
    for ep in episodes:
        # lerobot stamps frame k at k / fps: the recording's sim time must agree
        t = ep.rec.t[ep.start:ep.stop]
        drift = np.abs(t - t[0] - np.arange(len(t)) / fps)
        if drift.max() > TIME_TOLERANCE_S:
            k = int(np.argmax(drift))
            raise ExportError(f"{ep.rec.path}: tick {ep.start + k} is {drift[k]:.2e} s off "
                              f"its frame time at {fps} fps (tolerance {TIME_TOLERANCE_S} s)")
    return ExportPlan(fps=fps, features=features, episodes=episodes, cameras=cameras,
                      scene_name=first.scene.name, scene_hash=first.scene_hash)


def _nearest(t_frames: np.ndarray, t: np.ndarray) -> np.ndarray:
    """For each time in ``t``, the index of the closest time in sorted ``t_frames``."""
    hi = np.clip(np.searchsorted(t_frames, t), 1, len(t_frames) - 1)
    lo = hi - 1
    return np.where(np.abs(t_frames[hi] - t) < np.abs(t - t_frames[lo]), hi, lo)


def episode_frames(plan: ExportPlan, ep: Episode) -> Iterator[dict[str, Any]]:
    """The episode's ticks as lerobot frame dicts (without ``task``)."""
    rec, sl = ep.rec, slice(ep.start, ep.stop)
    t = rec.t[sl]
    env = np.concatenate([rec.body_pos[sl], rec.body_quat[sl]], axis=2).reshape(len(t), -1)
    images = {}
    for key, (kind, cam) in plan.cameras.items():
        fs = getattr(rec, kind)[cam]
        order = np.argsort(fs.t, kind="stable")
        images[key] = (fs, order[_nearest(fs.t[order], t)] if len(fs) > 1
                       else np.zeros(len(t), int))
    q, qd, q_des = (a[sl].astype(np.float32) for a in (rec.q, rec.qd, rec.q_des))
    env = env.astype(np.float32)
    for k in range(len(t)):
        frame: dict[str, Any] = {"observation.state": q[k], "observation.velocity": qd[k],
                                 "observation.environment_state": env[k], "action": q_des[k]}
        for key, (fs, idx) in images.items():
            img = fs.image(int(idx[k]))
            if img.shape != plan.features[key]["shape"]:
                raise ExportError(f"{rec.path}: {fs.topic} frame {int(idx[k])} is "
                                  f"{img.shape}, not {plan.features[key]['shape']}")
            frame[key] = img
        yield frame


def _sources(plan: ExportPlan, task: str) -> dict[str, Any]:
    return {"scene": plan.scene_name, "scene_hash": plan.scene_hash, "task": task,
            "episodes": [{"episode_index": i, "recording": ep.rec.path.name,
                          "ticks": [ep.start, ep.stop], "seq0": int(ep.rec.seq[ep.start]),
                          "sim_time0": float(ep.rec.t[ep.start]), "success": ep.rec.success}
                         for i, ep in enumerate(plan.episodes)]}


def write_lerobot(plan: ExportPlan, out: str | Path, task: str,
                  repo_id: str | None = None) -> Path:
    """Write the plan as a LeRobotDataset at ``out`` (which must not exist); returns ``out``."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as e:
        raise ExportError(f"{LEROBOT_HINT} ({e})") from None
    out = Path(out).absolute()
    if out.exists():
        raise ExportError(f"{out}: already exists; choose a new folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    root = staging / out.name
    try:
        ds = LeRobotDataset.create(repo_id or f"realissim/{out.name}", fps=plan.fps,
                                   features=plan.features, root=root, robot_type=ROBOT_TYPE,
                                   use_videos=False)
        for ep in plan.episodes:
            for frame in episode_frames(plan, ep):
                frame["task"] = task
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()
        (root / SOURCES_FILE).write_text(json.dumps(_sources(plan, task), indent=1))
        root.rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``realissim-export``."""
    p = argparse.ArgumentParser(prog="realissim-export", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", required=True, help="folder of MCAP recordings")
    p.add_argument("--to", required=True, choices=FORMATS, help="dataset format")
    p.add_argument("out", help="the dataset folder to create (must not exist)")
    p.add_argument("--task", default=None,
                   help="the task text of every frame (default: the scene's name)")
    p.add_argument("--repo-id", default=None, help="dataset id (default realissim/<OUT name>)")
    p.add_argument("--include-failed", action="store_true",
                   help="also export demos whose recording says they failed")
    return add_common(p)


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``realissim-export``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if Path(args.out).exists():
            raise ExportError(f"{args.out}: already exists; choose a new folder")
        plan = plan_export(load_folder(args.demos), include_failed=args.include_failed)
        out = write_lerobot(plan, args.out, args.task or plan.scene_name, args.repo_id)
    except (ExportError, RecordingError) as e:
        print(f"realissim-export: error: {e}", file=sys.stderr)
        return 2
    frames = sum(ep.stop - ep.start for ep in plan.episodes)
    print(f"wrote {out}: {len(plan.episodes)} episodes, {frames} frames at {plan.fps} fps, "
          f"features {sorted(plan.features)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
