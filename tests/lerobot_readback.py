"""Run in the lerobot venv: load a dataset with lerobot's own class and dump what it holds.

    python tests/lerobot_readback.py ROOT REPO_ID DUMP.npz

Writes every item's tensors stacked per key (images back to uint8 HWC) to DUMP.npz and the
dataset's metadata to DUMP.json, for the test in the project's venv to compare with the MCAP.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main(root: str, repo_id: str, dump: str) -> None:
    """Load ROOT through ``LeRobotDataset`` and write DUMP.npz / DUMP.json."""
    ds = LeRobotDataset(repo_id, root=root)
    items = [ds[i] for i in range(len(ds))]
    arrays: dict[str, np.ndarray] = {}
    for key in items[0]:
        if key == "task":
            continue
        col = np.stack([np.asarray(it[key]) for it in items])
        if key in ds.meta.camera_keys:
            # lerobot hands images out as float CHW in [0, 1] (x / 255): undo that exactly
            col = np.rint(col * 255.0).astype(np.uint8).transpose(0, 2, 3, 1)
        arrays[key] = col
    np.savez(dump, **arrays)
    meta = {"fps": ds.fps, "num_frames": ds.num_frames, "num_episodes": ds.num_episodes,
            "features": ds.features, "camera_keys": list(ds.meta.camera_keys),
            "robot_type": ds.meta.robot_type, "tasks": [it["task"] for it in items],
            "episode_lengths": [int(n) for n in ds.meta.episodes["length"]]}
    Path(dump).with_suffix(".json").write_text(json.dumps(meta, default=list))


if __name__ == "__main__":
    main(*sys.argv[1:4])
