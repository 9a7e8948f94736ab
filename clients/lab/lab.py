"""``Lab``: the stand-in real world in-process (physics, robot, cameras, truth), no Zenoh."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from realissim.protocol.capture import Capture, View
from realissim.protocol.messages import CameraInfo, LabTruth

from .config import CameraCal, LabConfig, load_config
from .world import LabWorld


class CameraSensor:
    """What a real camera adds to a perfect render: pixel noise (the gap knob)."""

    def __init__(self, noise_std: float, seed: int):
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng(seed)

    def expose(self, img: np.ndarray) -> np.ndarray:
        """The image as the sensor delivers it (uint8, same shape)."""
        if self.noise_std <= 0:
            return img
        noise = self._rng.standard_normal(img.shape, dtype=np.float32) * self.noise_std
        return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def camera_info(cal: CameraCal) -> CameraInfo:
    """The ``camera/<name>/info`` message of a calibrated camera."""
    return CameraInfo(cal.width, cal.height, np.array(cal.K), np.array(cal.T_world_cam))


class Lab:
    """The lab world usable in one process: ``step``, ``render``, ``set_target``, ``truth``.

    Rendering uses a separate MjData fed from snapshots, so it never disturbs the
    physics; the renderer is created lazily in the thread that first renders.
    """

    def __init__(self, cfg: LabConfig | str | None = None, cameras: Sequence[str] | None = None):
        if not isinstance(cfg, LabConfig):
            cfg = load_config(cfg)
        if cameras is not None:
            cfg = cfg.with_overrides(cameras=list(cameras))
        self.cfg = cfg
        self.world = LabWorld(cfg)
        self.sensor = CameraSensor(cfg.gap.pixel_noise, cfg.gap.seed)
        self._renderer = None
        self._view = mujoco.MjData(self.world.model)
        self._truth_seq = 0

    # ------------------------------------------------------------ physics and robot
    @property
    def time(self) -> float:
        """Simulated time in seconds."""
        return self.world.time

    @property
    def camera_names(self) -> list[str]:
        """Names of the real cameras, config order."""
        return [c.name for c in self.cfg.cameras]

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (1 ms each by default)."""
        self.world.step(n)

    def step_to(self, t: float) -> int:
        """Step until sim time reaches ``t`` (rounded down to whole steps); returns steps taken."""
        n = int(np.floor(t / self.world.dt + 1e-6)) - self.world.nstep
        if n > 0:
            self.world.step(n)
        return max(n, 0)

    def set_target(self, q, dq=None) -> None:
        """Command the robot's joint position target (CommandError if refused)."""
        self.world.set_target(q, dq)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured (q, dq)."""
        return self.world.joint_state()

    def truth(self, stamp: float = 0.0) -> LabTruth:
        """Ground truth now: robot q and the block's pose and twist."""
        q, _ = self.world.joint_state()
        msg = LabTruth(self._truth_seq, stamp, self.world.time, q, self.world.bodies())
        self._truth_seq += 1
        return msg

    # ------------------------------------------------------------ cameras
    def camera_info(self, name: str) -> CameraInfo:
        """Intrinsics and pose of camera ``name`` (the true calibration)."""
        return camera_info(self.cfg.camera(name))

    def _view_now(self) -> mujoco.MjData:
        _, qpos = self.world.snapshot()
        self._view.qpos[:] = qpos
        mujoco.mj_kinematics(self.world.model, self._view)
        mujoco.mj_camlight(self.world.model, self._view)
        return self._view

    @property
    def renderer(self):
        """The lazily created renderer of ``cfg.render.backend`` (OpenGL: the calling thread's)."""
        if self._renderer is None:
            from .render import make_renderer

            self._renderer = make_renderer(self.world.model, self.cfg.cameras, self.cfg.render)
        return self._renderer

    def render(self, name: str) -> np.ndarray:
        """Camera ``name``'s image of the current state, as the sensor delivers it."""
        img = self.renderer.render(self._view_now(), name)
        return self.sensor.expose(img)

    def render_all(self) -> dict[str, np.ndarray]:
        """One image per real camera, all of the same instant."""
        imgs = self.renderer.render_all(self._view_now())
        return {c: self.sensor.expose(imgs[c]) for c in self.camera_names}

    def capture(self, depth_noise: float | None = None, seed: int = 0, tag: str = "") -> Capture:
        """Every camera's view now as a scene-build capture: the render, the block's mask and
        what the scene's own geoms show (``known``; the arm hides the rest) from the
        renderer's segmentation, the arm's q, and with ``depth_noise`` (m) a depth image
        ray-cast on the visual geoms with that sensor noise. Views are named
        ``<camera><tag>``."""
        m, d = self.world.model, self._view_now()
        block = np.nonzero(m.geom_bodyid == self.world.block_body)[0]
        static = np.nonzero(m.geom_bodyid == 0)[0]
        q, _ = self.world.joint_state()
        rng = np.random.default_rng(seed)
        views = []
        for c in self.cfg.cameras:
            ids = self.renderer.render_geom_ids(d, c.name)
            v = View(f"{c.name}{tag}", np.array(c.K), np.array(c.T_world_cam),
                     self.sensor.expose(self.renderer.render(d, c.name)),
                     masks={self.cfg.block.name: np.isin(ids, block)},
                     known=np.isin(ids, np.concatenate([block, static])) | (ids < 0),
                     robot_q=q.copy())
            if depth_noise is not None:
                v.depth = self._depth(v, d, rng, depth_noise)
            views.append(v)
        return Capture(views)

    def _depth(self, v: View, d: mujoco.MjData, rng, noise: float) -> np.ndarray:
        """Depth along the optical axis of every pixel of ``v`` (0: no hit), plus noise."""
        w, h = v.size
        vv, uu = np.mgrid[0:h, 0:w]
        o, dirs = v.rays_world(np.column_stack([uu.ravel(), vv.ravel()]).astype(float))
        n = len(dirs)
        gid, dist = np.zeros(n, np.int32), np.zeros(n)
        mujoco.mj_multiRay(self.world.model, d, o, dirs.ravel(),
                           np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, gid, dist, None, n,
                           10.0)
        z = dist * (dirs @ v.T_world_cam[:3, 2])
        return np.where(dist > 0, z + rng.normal(0, noise, n), 0.0).reshape(h, w)

    def close(self) -> None:
        """Free the renderer (call from the thread that rendered)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
