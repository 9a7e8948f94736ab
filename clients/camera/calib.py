"""Camera calibration for ``camera/<name>/info``: intrinsics and extrinsics from files or flags.

A calibration file is YAML with ``K`` (3x3, or ``[fx, fy, cx, cy]``), ``T_world_cam``
(4x4 camera-to-world, OpenCV axes) and optionally the ``width``/``height`` that K
belongs to. ``--calib twin``, a shipped scene's name or a twin scene file (one with
a ``cameras:`` list) mean "the scene the twin runs": the camera named like the
grabber is taken from the twin's ``scene`` queryable when the grabber starts (the
grabber parses no scene itself).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from realissim.protocol import Keys, ProtocolError, SceneDescription, request
from realissim.protocol.messages import CameraInfo
from realissim.protocol.strict import yaml_error

from .base import CameraConfigError

log = logging.getLogger("realissim.camera.calib")


@dataclass(frozen=True)
class Calibration:
    """What is known about a camera before it opens; any part may be missing."""

    K: np.ndarray | None = None  # (3, 3) at (width, height), if given
    T_world_cam: np.ndarray | None = None  # (4, 4)
    width: int | None = None
    height: int | None = None
    source: str = ""  # where it came from, for log lines
    from_twin: bool = False  # K and T come from the twin's scene (see calibration_from_twin)


def k_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole K from focal lengths and principal point (pixels)."""
    vals = np.array([fx, fy, cx, cy], np.float64)
    if not np.all(np.isfinite(vals)):
        raise CameraConfigError(f"intrinsics {vals.tolist()} must be finite numbers")
    if fx <= 0 or fy <= 0:
        raise CameraConfigError(f"intrinsics: focal lengths must be > 0, got fx={fx} fy={fy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _matrix(v: Any, where: str) -> np.ndarray:
    try:
        a = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        raise CameraConfigError(f"{where} is not a numeric matrix") from None
    if a.shape == (4,):
        return k_matrix(*a)
    if a.shape != (3, 3):
        raise CameraConfigError(f"{where} must be 3x3 or [fx, fy, cx, cy], got shape {a.shape}")
    return k_matrix(a[0, 0], a[1, 1], a[0, 2], a[1, 2])


def _pose(v: Any, where: str) -> np.ndarray:
    try:
        T = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        raise CameraConfigError(f"{where} is not a numeric 4x4 matrix") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CameraConfigError(f"{where} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise CameraConfigError(f"{where}: the rotation part is not a proper rotation")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise CameraConfigError(f"{where}: the last row must be [0, 0, 0, 1]")
    return T


def _size(d: dict, key: str, where: str) -> int | None:
    v = d.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise CameraConfigError(f"{where}: '{key}' must be a positive integer, got {v!r}")
    return v


def load_calibration(path: str | Path, camera: str) -> Calibration:
    """Read a calibration YAML, a scene file or a shipped scene's name for ``camera``."""
    path = Path(path)
    if not path.is_file() and path.suffix == "" and path.parent == Path("."):
        # "twin" or the name of a shipped scene, e.g. "pusht": the twin's own scene
        return Calibration(source=f"the twin's scene (--calib {path})", from_twin=True)
    try:
        d = yaml.safe_load(path.read_text())
    except OSError as e:
        raise CameraConfigError(f"--calib {path}: cannot read it ({e.strerror})") from None
    except yaml.YAMLError as e:
        raise CameraConfigError(yaml_error(f"--calib {path}", e)) from None
    if not isinstance(d, dict):
        raise CameraConfigError(f"--calib {path}: expected a YAML map with K and T_world_cam")
    if "cameras" in d:
        return Calibration(source=f"the twin's scene (--calib {path})", from_twin=True)
    unknown = set(d) - {"K", "T_world_cam", "width", "height", "name"}
    if unknown:
        raise CameraConfigError(f"--calib {path}: unknown keys {sorted(unknown)} (expected K, "
                                "T_world_cam, width, height)")
    w = f"--calib {path}"
    K = _matrix(d["K"], f"{w}: K") if d.get("K") is not None else None
    T = _pose(d["T_world_cam"], f"{w}: T_world_cam") if d.get("T_world_cam") is not None else None
    width, height = _size(d, "width", w), _size(d, "height", w)
    if K is not None and (width is None) != (height is None):
        raise CameraConfigError(f"{w}: give both width and height, or neither")
    return Calibration(K, T, width, height, str(path))


def calibration_from_scene(scene: SceneDescription, camera: str) -> Calibration:
    """The scene's K, T and size of ``camera`` (CameraConfigError if it has none to give)."""
    try:
        c = scene.camera(camera)
    except KeyError:
        raise CameraConfigError(f"the twin's scene {scene.name!r} has no camera {camera!r} (it "
                                f"has {[c.name for c in scene.cameras if c.real]})") from None
    if c.attach:
        raise CameraConfigError(f"the twin's camera {camera!r} is attached to {c.attach!r}; "
                                "its world pose is not fixed")
    return Calibration(np.asarray(c.K, np.float64), np.asarray(c.T, np.float64), c.width,
                       c.height, f"the twin's scene {scene.name!r} camera {camera!r}")


def calibration_from_twin(session: Any, keys: Keys, camera: str, cal: Calibration,
                          timeout: float = 5.0) -> Calibration:
    """Fill a ``from_twin`` calibration from the twin's ``scene`` queryable; others pass through.

    Explicit ``--intrinsics`` (a K without a size) win over the scene's K.
    """
    if not cal.from_twin:
        return cal
    try:
        ans = request(session, keys.scene, None, timeout)
        if not ans.get("ok", False):
            raise ProtocolError(f"refused: {ans.get('reason', '?')}")
        scene = SceneDescription.from_wire(ans)
    except (TimeoutError, ProtocolError) as e:
        raise CameraConfigError(f"{cal.source}: cannot get the twin's scene ({e})") from None
    got = calibration_from_scene(scene, camera)
    if cal.K is not None:
        return Calibration(cal.K, got.T_world_cam, cal.width, cal.height, cal.source)
    return got


def scale_K(K: np.ndarray, src: tuple[int, int], dst: tuple[int, int]) -> np.ndarray:
    """K for an image resized from ``src`` (w, h) to ``dst`` (pixel centres at integers)."""
    sx, sy = dst[0] / src[0], dst[1] / src[1]
    out = K.astype(np.float64).copy()
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def resolve_info(cal: Calibration, device_K: np.ndarray | None, width: int,
                 height: int) -> tuple[CameraInfo | None, str]:
    """The CameraInfo for frames of ``width`` x ``height``, or None and the reason why not.

    K comes from the calibration (rescaled if it was given for another size), else
    from the device; T_world_cam only from the calibration.
    """
    if cal.T_world_cam is None:
        return None, ("no extrinsics known (give --calib FILE.yaml with T_world_cam): "
                      "publishing no camera info")
    K = cal.K
    if K is not None and cal.width and (cal.width, cal.height) != (width, height):
        log.info("scaling K of %s from %dx%d to the frames' %dx%d", cal.source, cal.width,
                 cal.height, width, height)
        K = scale_K(K, (cal.width, cal.height), (width, height))
    if K is None:
        K = device_K
    if K is None:
        return None, ("no intrinsics known (the backend does not report them; give "
                      "--intrinsics FX FY CX CY or --calib): publishing no camera info")
    info = CameraInfo(width, height, np.asarray(K, np.float64), cal.T_world_cam)
    try:
        CameraInfo.decode(info.encode())  # the receiver's own checks, before anyone sees it
    except ProtocolError as e:
        return None, f"calibration rejected: {e}"
    return info, ""
