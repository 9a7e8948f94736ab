"""Visual-force correction C(s_t, o_rgb): decoded frames in, one wrench per body out.

It joins the three parts: the freshness policy (a :class:`~.frames.FrameClock`
decides which camera's newest frame is fresh), the device estimate
(:class:`~.estimator.PoseEstimator`) and the pose controller
(:class:`~.controller.PoseController`), whose wrench pulls the twin toward the
estimate. A camera whose newest frame is older than ``stale_s`` is ignored; with no
fresh camera the wrench is zero. Offline mode never calls it.

With ``correction.pipelined`` the device tick launched at one tick is collected at
the next: the refinement runs on the GPU while the host steps the physics and
publishes, and each new frame acts one tick later than without.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from realissim.protocol.messages import CameraFrame, CameraInfo

from ..render.gaussians import GaussianDensity
from ..scene import Scene
from .controller import PoseController
from .estimator import PoseEstimator, TickPath
from .frames import FrameClock, WallClock
from .interface import Correction, CorrectionError, WorldView

log = logging.getLogger(__name__)


@dataclass
class Estimate:
    """The host's copy of the visual estimate of the corrected bodies (device holds it)."""

    com: np.ndarray  # (nb, 3) world
    quat: np.ndarray  # (nb, 4)


class VisualCorrector:
    """Photometric pose tracking of the visual-force bodies and the wrench that follows."""

    def __init__(self, scene: Scene, model, idx, device: str = "cpu",
                 density: GaussianDensity | None = None, clock: FrameClock | None = None,
                 graphs: bool | None = None, path: TickPath | str | None = None):
        self.scene, self.cfg = scene, scene.correction
        self.clock: FrameClock = clock if clock is not None else WallClock()
        # ``path``: the refinement's launch path (estimator.TickPath; default new)
        self.estimator = PoseEstimator(scene, model, idx, device, density, graphs, path)
        e = self.estimator
        self.cams = e.cams
        self.bodies = e.bodies  # scene indices of the corrected bodies
        self.controller = PoseController(self.cfg, 1.0 / scene.physics.rate, e.mass,
                                         e.inertia, e.iquat, e.dof_mask)
        self.estimate: Estimate | None = None  # None: restart from the twin next tick
        self._frame_seq: dict[str, tuple[int, float]] = {}  # last staged (seq, stamp)
        self._launched: dict[str, CameraFrame] = {}  # pipelined: the frames on the device
        self._errors = np.zeros(e.C)  # last refinement's loss per camera (held between)

    # ------------------------------------------------------------ the interface
    def reset(self) -> None:
        """Forget the visual estimates (after a teleport of the twin)."""
        self.estimate = None

    def set_calibration(self, camera: str, info: CameraInfo) -> str | None:
        """Use calibration from ``camera/<name>/info``; returns a reason if it is refused."""
        e = self.estimator
        names = [c.name for c in self.cams]
        if camera not in names:
            return f"camera/info: {camera!r} is not a real camera of this scene"
        if (info.width, info.height) != (e.W, e.H):
            return (f"camera/info: {camera!r} is {info.width}x{info.height}, the scene's real "
                    f"cameras are {e.W}x{e.H}")
        try:
            e.set_camera(names.index(camera), info.T_world_cam, info.K)
        except CorrectionError as err:
            return f"camera/info: {camera!r}: {err}"
        return None

    def set_clock(self, clock: FrameClock) -> None:
        """Judge frame freshness by ``clock`` from now on (wall time or lockstep sim time)."""
        self.clock = clock

    def correct(self, frames: Mapping[str, CameraFrame], world: WorldView,
                wall_now: float) -> Correction:
        """One correction: the wrench (B, 6) world frame at each COM, per-camera info."""
        nb = len(self.scene.bodies)
        wrench = np.zeros((nb, 6))
        # pipelined: the tick launched last time has run on the device meanwhile; its
        # result gives this tick's wrench, and once it is collected the staging buffers
        # may take the new frames
        prev = self.estimator.collect() if self.cfg.pipelined else None
        acted, self._launched = self._launched, {}
        weights, new_frames, info, used = self._ingest(frames, world.sim_time, wall_now)
        e = self.estimator
        com, quat = e.twin_pose(world.body_pos, world.body_quat)
        vel = world.body_linvel[self.bodies]
        omega = world.body_angvel[self.bodies]
        init = self.estimate is None  # the device estimate restarts from the twin
        if init:
            self.controller.reset()
            self.estimate = Estimate(com.copy(), quat.copy())
            prev = None  # launched before the reset: it tracked another estimate
        if not weights.any() or self.cfg.iterations == 0:
            self.estimate = None  # nothing to track: start again from the twin when frames return
            self._errors = np.zeros(e.C)
            return Correction(wrench, info)
        # The estimate is not predicted with the twin's velocity: a twin moved by its
        # own correction would then carry the estimate along (positive feedback). It is
        # kept within a trust region around the twin instead. It is refined only when a
        # camera brought a new frame (cameras run at 30 Hz, the twin at 60+): in between
        # it is held and the wrench still acts.
        if self.cfg.pipelined:
            e.launch(weights, com, quat, init, new_frames, world.q, world.link_pos,
                     world.link_quat)
            self._launched = used
            # sync.cameras tells which frames act in this tick's wrench: the last tick's
            info = self._acting(info, acted if prev is not None else {}, world.sim_time,
                                wall_now)
            if prev is None:  # a new estimate: its first result acts from the next tick
                return Correction(wrench, info)
            out = prev
        else:
            out = e.tick(weights, com, quat, init, new_frames, world.q, world.link_pos,
                         world.link_quat)
        if out.nonfinite or not (np.isfinite(out.est_com).all()
                                 and np.isfinite(out.est_quat).all()):
            self.estimate = None
            return Correction(wrench, info, "non-finite correction gradient; estimate reset")
        if out.refined:
            self._errors = out.losses
        for k, cam in enumerate(self.cams):
            info[cam.name].update(error=float(self._errors[k]),
                                  gain=[float(x) for x in out.gains[k]])
        self.estimate = Estimate(out.est_com, out.est_quat)
        for k, b in enumerate(self.bodies):
            wrench[b] = self.controller.wrench(k, out.est_com[k], out.est_quat[k], com[k],
                                               quat[k], vel[k], omega[k])
        return Correction(wrench, info)

    # ------------------------------------------------------------ frames
    def _ingest(self, frames: Mapping[str, CameraFrame], sim_now: float, wall_now: float
                ) -> tuple[np.ndarray, bool, dict[str, dict], dict[str, CameraFrame]]:
        """Stage the new fresh frames; (per-camera weights 1 fresh / 0 stale or missing,
        whether any frame is new, the per-camera info with its current age, the frames
        used)."""
        e = self.estimator
        w = np.zeros(e.C, np.float32)
        info: dict[str, dict] = {}
        used: dict[str, CameraFrame] = {}
        new = False
        for k, cam in enumerate(self.cams):
            f = frames.get(cam.name)
            if f is None:  # no frame since start (or since the twin went offline)
                info[cam.name] = {"used": False, "age_ms": None}
                continue
            age = self.clock.age(f, wall_now, sim_now)
            info[cam.name] = c = {"used": False, "age_ms": age * 1e3}
            if not age <= self.cfg.stale_s:  # NaN ages are stale too
                continue
            if self._frame_seq.get(cam.name) != (f.seq, f.stamp):
                img = _rgb8(f, e.H, e.W)
                if img is None:
                    c["reason"] = "frame is not decoded rgb8 of the camera's size"
                    continue
                e.stage_frame(k, img)
                self._frame_seq[cam.name] = (f.seq, f.stamp)
                new = True
            w[k] = 1.0
            c.update(used=True, frame_stamp=f.stamp)
            used[cam.name] = f
        if new:
            e.upload_frames()
        return w, new, info, used

    def _acting(self, info: dict[str, dict], acted: Mapping[str, CameraFrame],
                sim_now: float, wall_now: float) -> dict[str, dict]:
        """``info`` as of the frames that act now (pipelined: those launched last tick)."""
        out = {}
        for name, c in info.items():
            c = {k: v for k, v in c.items() if k not in ("used", "frame_stamp")}
            f = acted.get(name)
            if f is not None:
                c.update(used=True, age_ms=self.clock.age(f, wall_now, sim_now) * 1e3,
                         frame_stamp=f.stamp)
            else:
                c["used"] = False
            out[name] = c
        return out


def _rgb8(f: CameraFrame, h: int, w: int) -> np.ndarray | None:
    """The frame's (h, w, 3) pixels without decoding, or None if it is not such rgb8."""
    if f.encoding != "rgb8" or (f.width, f.height) != (w, h) or len(f.data) != w * h * 3:
        return None
    return np.frombuffer(f.data, np.uint8).reshape(h, w, 3)
