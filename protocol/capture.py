"""The capture format: N calibrated RGB(-D) views of a cell, each with object masks.

On disk a capture is a folder: ``capture.yaml`` lists the views (name, intrinsics
``[fx, fy, cx, cy]``, ``T_world_cam`` in OpenCV axes, image size) and names one
``<view>.npz`` per view holding ``rgb`` (H, W, 3) uint8, optionally ``depth`` (H, W)
metres along the optical axis (0 or NaN: no reading) and ``known`` (H, W) bool
(False where something else hides the scene, so a missing mask says nothing), and
one ``mask_<object>`` (H, W) bool per object seen. A view may name the arm's joints when
it was taken (``robot_q``, 7 angles): views of the arm at several poses let its look be
fitted from every side.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml


class CaptureError(ValueError):
    """A capture that cannot be used; the message names the view and field."""


@dataclass
class View:
    """One calibrated camera image with its optional depth and object masks."""

    name: str
    K: np.ndarray  # (3, 3) OpenCV intrinsics
    T_world_cam: np.ndarray  # (4, 4) camera-to-world, OpenCV axes (x right, y down, z forward)
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray | None = None  # (H, W) float metres along z; 0/NaN: none
    masks: dict[str, np.ndarray] = field(default_factory=dict)  # object -> (H, W) bool
    known: np.ndarray | None = None  # (H, W) bool; False: hidden by an occluder
    robot_q: np.ndarray | None = None  # (7,) the arm's joints in this view; None: unknown

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.rgb.shape[1], self.rgb.shape[0]

    def check(self) -> None:
        """Raise CaptureError naming the first inconsistent field."""
        w = f"view {self.name!r}"
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3 or self.rgb.dtype != np.uint8:
            raise CaptureError(f"{w}.rgb: need (H, W, 3) uint8, got {self.rgb.shape} "
                               f"{self.rgb.dtype}")
        hw = self.rgb.shape[:2]
        if self.K.shape != (3, 3) or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise CaptureError(f"{w}.K: need a 3x3 intrinsic matrix with fx, fy > 0")
        R = self.T_world_cam[:3, :3]
        if self.T_world_cam.shape != (4, 4) or np.abs(R @ R.T - np.eye(3)).max() > 1e-4:
            raise CaptureError(f"{w}.T_world_cam: must be a 4x4 rigid transform")
        if self.depth is not None and self.depth.shape != hw:
            raise CaptureError(f"{w}.depth: shape {self.depth.shape}, image is {hw}")
        if self.known is not None and self.known.shape != hw:
            raise CaptureError(f"{w}.known: shape {self.known.shape}, image is {hw}")
        if self.robot_q is not None and (np.shape(self.robot_q) != (7,)
                                         or not np.isfinite(self.robot_q).all()):
            raise CaptureError(f"{w}.robot_q: need 7 finite joint angles, got "
                               f"{np.shape(self.robot_q)}")
        for k, m in self.masks.items():
            if m.shape != hw or m.dtype != bool:
                raise CaptureError(f"{w}.masks[{k!r}]: need a bool {hw} mask, got {m.shape} "
                                   f"{m.dtype}")

    def rays_world(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World origin (3,) and unit directions (N, 3) of the rays through pixels (N, 2)."""
        Kinv = np.linalg.inv(self.K)
        d = np.column_stack([uv, np.ones(len(uv))]) @ Kinv.T @ self.T_world_cam[:3, :3].T
        return self.T_world_cam[:3, 3].copy(), d / np.linalg.norm(d, axis=1, keepdims=True)

    def points_world(self, select: np.ndarray | None = None) -> np.ndarray:
        """World points (N, 3) of the valid depth pixels (of ``select`` (H, W) bool, if given)."""
        if self.depth is None:
            raise CaptureError(f"view {self.name!r}: has no depth")
        ok = np.isfinite(self.depth) & (self.depth > 0)
        if select is not None:
            ok &= select
        v, u = np.nonzero(ok)
        z = self.depth[v, u]
        Kinv = np.linalg.inv(self.K)
        pc = np.column_stack([u, v, np.ones(len(u))]) @ Kinv.T * z[:, None]
        return pc @ self.T_world_cam[:3, :3].T + self.T_world_cam[:3, 3]

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and camera depths (N,) of world points (N, 3)."""
        T = np.linalg.inv(self.T_world_cam)
        pc = pts @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (pc[:, :2] / z[:, None]) * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2],
                                                                              self.K[1, 2]]
        return uv, z


@dataclass
class Capture:
    """Calibrated views of one cell at one instant."""

    views: list[View]

    def check(self) -> None:
        """Raise CaptureError for an empty capture, duplicate names or a bad view."""
        if not self.views:
            raise CaptureError("capture: no views")
        names = [v.name for v in self.views]
        if len(set(names)) != len(names):
            raise CaptureError(f"capture: view names must be unique, got {names}")
        for v in self.views:
            v.check()

    @property
    def objects(self) -> list[str]:
        """Names of the objects masked in any view, first-seen order."""
        out: list[str] = []
        for v in self.views:
            out += [k for k in v.masks if k not in out]
        return out

    @property
    def has_depth(self) -> bool:
        """Whether every view carries depth."""
        return all(v.depth is not None for v in self.views)


def save_capture(capture: Capture, folder: str | Path) -> Path:
    """Write ``capture`` as ``folder/capture.yaml`` plus one npz per view; returns the yaml."""
    capture.check()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for v in capture.views:
        arrays = {"rgb": v.rgb}
        if v.depth is not None:
            arrays["depth"] = v.depth.astype(np.float32)
        if v.known is not None:
            arrays["known"] = v.known
        arrays.update({f"mask_{k}": m for k, m in v.masks.items()})
        np.savez_compressed(folder / f"{v.name}.npz", **arrays)
        K = v.K
        entries.append({"name": v.name, "width": v.size[0], "height": v.size[1],
                        "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                       float(K[1, 2])],
                        "T_world_cam": np.asarray(v.T_world_cam, float).tolist(),
                        "file": f"{v.name}.npz"})
        if v.robot_q is not None:
            entries[-1]["robot_q"] = [float(x) for x in v.robot_q]
    out = folder / "capture.yaml"
    out.write_text(yaml.safe_dump({"views": entries}, sort_keys=False))
    return out


def load_capture(path: str | Path) -> Capture:
    """Read a capture folder (or its ``capture.yaml``), validated."""
    p = Path(path)
    p = p / "capture.yaml" if p.is_dir() else p
    if not p.is_file():
        raise CaptureError(f"capture: no such file {str(p)!r}")
    try:
        d = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise CaptureError(f"{p}: not valid YAML: {e}") from None
    if not isinstance(d, dict) or not isinstance(d.get("views"), list):
        raise CaptureError(f"{p}: need a mapping with a 'views' list")
    views = []
    for i, e in enumerate(d["views"]):
        where = f"views[{i}]"
        try:
            fx, fy, cx, cy = (float(x) for x in e["intrinsics"])
            T = np.asarray(e["T_world_cam"], dtype=np.float64)
            name, fname = str(e["name"]), str(e["file"])
            w, h = int(e["width"]), int(e["height"])
            rq = None if e.get("robot_q") is None else np.asarray(e["robot_q"], np.float64)
        except (KeyError, TypeError, ValueError) as ex:
            raise CaptureError(f"{p}: {where}: need name, width, height, intrinsics [fx, fy, "
                               f"cx, cy], T_world_cam (4x4) and file ({ex!r})") from None
        f = p.parent / fname
        if not f.is_file():
            raise CaptureError(f"{p}: {where}.file: no such file {str(f)!r}")
        with np.load(f) as z:
            if "rgb" not in z:
                raise CaptureError(f"{f}: no 'rgb' array")
            masks = {k[5:]: z[k].astype(bool) for k in z.files if k.startswith("mask_")}
            v = View(name, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), T, z["rgb"],
                     z["depth"].astype(np.float64) if "depth" in z else None, masks,
                     z["known"].astype(bool) if "known" in z else None, rq)
        if v.size != (w, h):
            raise CaptureError(f"{p}: {where}: images are {v.size}, the entry says {(w, h)}")
        views.append(v)
    cap = Capture(views)
    cap.check()
    return cap
