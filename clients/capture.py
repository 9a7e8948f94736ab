"""realissim-capture: grab calibrated views of the cell from the camera streams for
``twind scene build``.

Subscribes to every real camera's ``camera/<name>/rgb`` and ``camera/<name>/info`` (the
``realissim-camera`` grabbers, or the lab), and at the press of Enter (or with ``--once``
as soon as every camera has sent a frame and its calibration) writes one capture: per
camera the newest frame, its intrinsics and pose, and object masks cut by colour
(``--mask tblock=#c23d30``: pixels whose hue lies within ``--hue-tol`` degrees of that
colour's, saturated and bright enough; hue survives the shading that changes brightness).
Masks can also be drawn later and added to the view's npz as ``mask_<object>``. Each view
also keeps the arm's joints (``robot_q``) from ``robot/measured`` (the follower) or the
lab's ``lab/robot/state`` when one arrived in the last second: captures at several arm poses
let ``twind scene appearance`` fit the links' look from every side.

    realissim-capture --connect tcp/gpu-box:7457 --out captures/cell --mask tblock=#c23d30
    realissim-capture --connect tcp/127.0.0.1:7457 --out cap --once --cameras front,side

With ``--once`` the capture is ``OUT``; otherwise each Enter writes ``OUT/NNN`` and ``q``
or end of input stops. The streams carry no depth, so a capture made here builds its ground
from the calibration (``twind scene build --ground calibration``).
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from realissim.protocol.capture import Capture, View, save_capture
from realissim.protocol.cli import add_common, entry
from realissim.protocol.keys import Keys
from realissim.protocol.messages import (
    CameraFrame,
    CameraInfo,
    JointState,
    ProtocolError,
    RobotMeasured,
)
from realissim.protocol.session import add_session_args, session_from_args

log = logging.getLogger("realissim.capture")


@dataclass(frozen=True)
class ColorMask:
    """An object's mask by hue: within ``hue_tol`` degrees of ``color``'s hue, saturation
    at least ``min_sat`` and value at least ``min_val`` (all in [0, 1] but the hue)."""

    name: str
    color: tuple[float, float, float]
    hue_tol: float = 15.0
    min_sat: float = 0.35
    min_val: float = 0.08

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """The (H, W) bool mask of ``rgb`` (H, W, 3) uint8."""
        h, s, v = hsv(rgb.astype(np.float64) / 255.0)
        h0 = hsv(np.asarray(self.color, np.float64)[None, None])[0][0, 0]
        dh = np.abs((h - h0 + 180.0) % 360.0 - 180.0)
        return (dh <= self.hue_tol) & (s >= self.min_sat) & (v >= self.min_val)


def hsv(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hue (degrees), saturation and value of float RGB in [0, 1] (..., 3)."""
    mx, mn = rgb.max(-1), rgb.min(-1)
    c = mx - mn
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        h = np.where(mx == r, (g - b) / c % 6.0, np.where(mx == g, (b - r) / c + 2.0,
                                                          (r - g) / c + 4.0))
        s = np.where(mx > 0, c / mx, 0.0)
    return np.where(c > 0, h * 60.0, 0.0), s, mx


def parse_mask(text: str, hue_tol: float) -> ColorMask:
    """``NAME=#rrggbb`` or ``NAME=R,G,B`` (0..1 or 0..255) as a ColorMask."""
    m = re.fullmatch(r"([A-Za-z_][\w-]*)=(.+)", text.strip())
    if not m:
        raise ValueError(f"--mask {text!r}: want NAME=#rrggbb or NAME=R,G,B")
    name, spec = m.groups()
    if re.fullmatch(r"#?[0-9a-fA-F]{6}", spec):
        h = spec.lstrip("#")
        rgb = tuple(int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4))
    else:
        try:
            vals = [float(x) for x in spec.split(",")]
        except ValueError:
            vals = []
        if len(vals) != 3 or min(vals) < 0 or max(vals) > 255:
            raise ValueError(f"--mask {text!r}: the colour must be #rrggbb or three numbers")
        rgb = tuple(v / 255.0 for v in vals) if max(vals) > 1 else tuple(vals)
    if max(rgb) - min(rgb) < 0.1:
        raise ValueError(f"--mask {text!r}: a grey colour has no hue to cut by")
    return ColorMask(name, rgb, hue_tol)


class Grabber:
    """The newest frame and calibration of every real camera on the wire."""

    def __init__(self, session, keys: Keys, cameras: list[str] | None = None):
        self.keys, self.cameras = keys, cameras
        self.frames: dict[str, CameraFrame] = {}
        self.infos: dict[str, CameraInfo] = {}
        self.robot: tuple[float, np.ndarray] | None = None  # (receive time, q) newest
        self.lock = threading.Lock()
        self.subs = [session.declare_subscriber(keys.camera_rgb_all, self._on_frame),
                     session.declare_subscriber(keys.camera_info_all, self._on_info),
                     session.declare_subscriber(keys.robot_measured, self._on_robot),
                     session.declare_subscriber(keys.lab_robot_state, self._on_robot)]

    def _name(self, key: str) -> str | None:
        name = self.keys.camera_from_key(key)
        if name is None or (self.cameras is not None and name not in self.cameras):
            return None
        return name

    def _on_frame(self, sample) -> None:
        self._keep(sample, CameraFrame, self.frames)

    def _on_info(self, sample) -> None:
        self._keep(sample, CameraInfo, self.infos)

    def _on_robot(self, sample) -> None:
        cls = RobotMeasured if str(sample.key_expr) == self.keys.robot_measured else JointState
        try:
            q = cls.decode(sample.payload.to_bytes()).q
        except ProtocolError as e:
            log.warning("ignoring a bad %s: %s", cls.KIND, e)
            return
        with self.lock:
            self.robot = (time.monotonic(), np.array(q, np.float64))

    def robot_q(self, max_age: float = 1.0) -> np.ndarray | None:
        """The arm's newest joints, None when none arrived in the last ``max_age`` s."""
        with self.lock:
            r = self.robot
        return None if r is None or time.monotonic() - r[0] > max_age else r[1].copy()

    def _keep(self, sample, cls, store: dict) -> None:
        """Decode one message of a camera we want and keep it as that camera's newest."""
        name = self._name(str(sample.key_expr))
        if name is None:
            return
        try:
            msg = cls.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            log.warning("ignoring a bad %s of %s: %s", cls.KIND, name, e)
            return
        with self.lock:
            store[name] = msg

    def ready(self) -> list[str]:
        """The cameras with both a frame and a calibration of the frame's size."""
        with self.lock:
            names = [n for n, f in self.frames.items() if n in self.infos
                     and (self.infos[n].width, self.infos[n].height) == (f.width, f.height)]
        want = self.cameras if self.cameras is not None else names
        return [n for n in want if n in names]

    def seen(self) -> set[str]:
        """The cameras that sent a frame or a calibration."""
        with self.lock:
            return set(self.frames) | set(self.infos)

    def wait(self, timeout: float, settle: float = 1.5) -> list[str]:
        """Wait until every asked camera is ready; with none named, until every camera seen is
        ready and ``settle`` s have passed since the first one (so the slower ones show up)."""
        t0 = time.monotonic()
        t_first = None
        while True:
            got = self.ready()
            now = time.monotonic()
            if self.cameras is not None:
                if len(got) == len(self.cameras):
                    return got
            elif got:
                t_first = now if t_first is None else t_first
                if len(got) == len(self.seen()) and now - t_first >= settle:
                    return got
            if now - t0 > timeout:
                return got
            time.sleep(0.05)

    def capture(self, masks: list[ColorMask]) -> Capture:
        """The newest view of every ready camera, masks cut."""
        views = []
        q = self.robot_q()
        for name in self.ready():
            with self.lock:
                f, info = self.frames[name], self.infos[name]
            rgb = f.image()
            views.append(View(name, np.asarray(info.K, np.float64),
                              np.asarray(info.T_world_cam, np.float64), np.array(rgb),
                              masks={m.name: m(rgb) for m in masks}, robot_q=q))
        return Capture(views)

    def close(self) -> None:
        """Undeclare the subscribers."""
        for s in self.subs:
            s.undeclare()


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``realissim-capture``."""
    p = argparse.ArgumentParser(prog="realissim-capture", description=__doc__.split("\n")[0])
    add_session_args(p)
    p.add_argument("--out", required=True, help="capture folder to write")
    p.add_argument("--cameras", default=None, help="comma-separated cameras (default: all)")
    p.add_argument("--mask", action="append", default=[], metavar="NAME=COLOR",
                   help="an object's mask by colour (#rrggbb or R,G,B); repeatable")
    p.add_argument("--hue-tol", type=float, default=15.0, help="mask hue tolerance, degrees")
    p.add_argument("--once", action="store_true",
                   help="write one capture as soon as every camera is ready, then exit")
    p.add_argument("--frames-wait", type=float, default=10.0,
                   help="seconds to wait for the cameras' frames and calibration")
    return add_common(p)


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``realissim-capture``."""
    p = build_parser()
    args = p.parse_args(argv)
    try:
        masks = [parse_mask(m, args.hue_tol) for m in args.mask]
    except ValueError as e:
        p.error(str(e))
    if not 0 < args.hue_tol <= 90:
        p.error(f"--hue-tol must lie in (0, 90], got {args.hue_tol}")
    cameras = [c for c in args.cameras.split(",") if c] if args.cameras else None
    out = Path(args.out)
    with session_from_args(args) as session:
        grab = Grabber(session, Keys(args.twin), cameras)
        try:
            got = grab.wait(args.frames_wait)
            missing = sorted(set(cameras or []) - set(got))
            if not got or missing:
                print(f"realissim-capture: no frame with calibration from "
                      f"{', '.join(missing) or 'any camera'} within {args.frames_wait:g} s "
                      "(is a camera grabber or the lab publishing to this twin?)",
                      file=sys.stderr)
                return 1
            if args.once:
                return _write(grab.capture(masks), out)
            print(f"cameras {', '.join(got)}: Enter captures, q + Enter stops", flush=True)
            k = 0
            for line in sys.stdin:
                if line.strip().lower() in ("q", "quit", "exit"):
                    break
                if _write(grab.capture(masks), out / f"{k:03d}") == 0:
                    k += 1
            return 0
        finally:
            grab.close()


def _write(cap: Capture, folder: Path) -> int:
    path = save_capture(cap, folder)
    sizes = {v.name: f"{v.size[0]}x{v.size[1]}" for v in cap.views}
    cover = {f"{v.name}.{k}": f"{m.mean() * 100:.1f}%" for v in cap.views
             for k, m in v.masks.items()}
    print(f"realissim-capture: wrote {path} ({sizes}{'; masks ' + str(cover) if cover else ''})",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
