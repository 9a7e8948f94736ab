"""The twin's own images, rendered off the tick thread.

Two kinds of camera are rendered from the twin's link poses: virtual cameras
(``render/<cam>``, at their scene rate, for policies) and the twin's view of each
real camera (``view/<cam>``, at a low rate, for dashboards to overlay on the real
frames). A :class:`RenderWorker` owns the rendering on its own thread: the tick
hands it the newest poses (:meth:`RenderWorker.offer`, which never blocks), and
the worker renders whatever is due from the newest poses it holds. Poses that
arrive while it renders replace each other, so a slow render skips frames instead
of queueing them or delaying a tick.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .render.gaussians import GaussianDensity, build_scene_gaussians
from .scene import CameraConfig, Scene
from .views import SceneRenderer

log = logging.getLogger(__name__)

# the twin's view of a real camera, for dashboards: low, since it is only looked at
DEFAULT_VIEW_HZ = 2.0


class VirtualCameras:
    """One renderer per virtual camera (static or attached to a robot link), each at its rate."""

    def __init__(self, scene: Scene, model, idx, device: str = "cpu",
                 density: GaussianDensity | None = None, rate_scale: float = 1.0):
        self.tick_rate = scene.physics.rate
        cams = [c for c in scene.cameras if not c.real and c.rate > 0]
        g = build_scene_gaussians(scene, model, idx, density) if cams else None
        self.cams: list[tuple[CameraConfig, SceneRenderer, int, int]] = []
        for k, c in enumerate(cams):
            every = max(1, round(self.tick_rate / (c.rate * rate_scale)))
            # cameras of one rate take turns (a phase each), so one tick renders one of them
            self.cams.append((c, SceneRenderer(scene, model, idx, [c], device, gaussians=g),
                              every, k % every))

    def due(self, seq: int) -> list[str]:
        """Names of the cameras to render at tick ``seq``."""
        return [c.name for c, _, every, phase in self.cams if seq % every == phase]

    def render(self, name: str, link_pos: np.ndarray, link_quat: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 image of camera ``name`` for the given link poses."""
        for c, r, _, _ in self.cams:
            if c.name == name:
                return r.render(link_pos, link_quat)[0]
        raise KeyError(name)


@dataclass(frozen=True)
class CameraJob:
    """One camera the worker renders: its name, what it is, its rate in sim seconds."""

    name: str
    kind: str  # "render" (a virtual camera) or "view" (the twin's view of a real camera)
    rate: float  # Hz of sim time


class Views(Protocol):
    """What a render worker draws: its cameras, and one image of a camera from link poses."""

    jobs: list[CameraJob]

    def render(self, name: str, link_pos: np.ndarray, link_quat: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 image of camera ``name``."""
        ...

    def set_calibration(self, name: str, K: np.ndarray, T_world_cam: np.ndarray,
                        width: int, height: int) -> str | None:
        """Use a grabber's calibration for real camera ``name``; the reason if refused."""
        ...


class SceneViews:
    """Renderers of the virtual cameras and of the twin's views of the real cameras."""

    def __init__(self, scene: Scene, model, idx, device: str = "cpu",
                 view_hz: float = DEFAULT_VIEW_HZ, virtual: bool = True,
                 density: GaussianDensity | None = None):
        if not view_hz >= 0:
            raise ValueError(f"view_hz must be >= 0, got {view_hz}")
        self.jobs: list[CameraJob] = []
        for c in scene.cameras:
            if c.real and view_hz > 0:
                self.jobs.append(CameraJob(c.name, "view", float(view_hz)))
            elif not c.real and virtual and c.rate > 0:
                self.jobs.append(CameraJob(c.name, "render", float(c.rate)))
        names = {j.name for j in self.jobs}
        cams = [c for c in scene.cameras if c.name in names]
        g = build_scene_gaussians(scene, model, idx, density) if cams else None
        self._renderers = {c.name: SceneRenderer(scene, model, idx, [c], device, gaussians=g)
                           for c in cams}
        # calibrations from the tick thread wait here for the renderer's next frame: the
        # tick never waits for a render in progress (one dict store is atomic)
        self._pending: dict[str, CameraConfig] = {}

    def render(self, name: str, link_pos: np.ndarray, link_quat: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 image of camera ``name`` for the given link poses."""
        r = self._renderers[name]
        new = self._pending.pop(name, None)
        if new is not None:
            r.cams = [new]
        return r.render(link_pos, link_quat)[0]

    def set_calibration(self, name: str, K: np.ndarray, T_world_cam: np.ndarray,
                        width: int, height: int) -> str | None:
        """Render real camera ``name`` with a grabber's calibration; the reason if refused."""
        r = self._renderers.get(name)
        if r is None:
            return None  # not rendered here (views off, or not a real camera)
        c = r.cams[0]
        if (width, height) != (c.width, c.height):
            return (f"camera/info: {name!r} is {width}x{height}; its twin view renders "
                    f"{c.width}x{c.height}")
        self._pending[name] = dataclasses.replace(c, K=np.array(K, np.float64),
                                                  T=np.array(T_world_cam, np.float64))
        return None


def private_device(device: str) -> str:
    """A warp device for the render worker: on CUDA a context of its own, else ``device``.

    Warp keeps one current stream per device for every thread, so a stream switched
    in the worker would reorder the tick's kernels. A second CUDA context is a second
    warp device with streams of its own: the worker's launches and copies can never
    land on, or wait behind, the tick's stream.
    """
    import warp as wp

    d = wp.get_device(device)
    if not d.is_cuda:
        return device
    alias = f"{d.alias}-render"
    try:
        return wp.get_device(alias).alias
    except (RuntimeError, ValueError, KeyError):
        pass
    try:
        # warp >= 1.10 keeps its runtime in warp._src.context (no public ``wp.context``)
        ctx_mod = getattr(wp, "context", None) or importlib.import_module("warp._src.context")
        core = ctx_mod.runtime.core
        prev = core.wp_cuda_context_get_current()
        ctx = core.wp_cuda_context_create(d.ordinal)
        core.wp_cuda_context_set_current(prev)  # the caller's thread keeps its context
        if ctx:
            return wp.map_cuda_device(alias, ctx).alias
        why = "the driver refused"
    except Exception as e:  # warp internals moved: still render, on the shared device
        why = f"{type(e).__name__}: {e}"
    log.warning("no second CUDA context on %s (%s): renders share the tick's stream", d, why)
    return device


@dataclass(frozen=True)
class PoseSnapshot:
    """The link poses after one tick, copied for the render worker."""

    seq: int
    sim_time: float
    link_pos: np.ndarray
    link_quat: np.ndarray


@dataclass
class RenderStats:
    """What the worker did; read it from any thread (plain counters)."""

    offered: int = 0  # poses handed over by the tick
    replaced: int = 0  # poses overwritten before the worker took them
    rendered: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)  # slots missed while it was busy
    failed: int = 0

    def as_dict(self) -> dict:
        """The counters as plain types (the ``info`` answer)."""
        return {"offered": self.offered, "replaced": self.replaced,
                "rendered": dict(self.rendered), "skipped": dict(self.skipped),
                "failed": self.failed}


Publish = Callable[[CameraJob, np.ndarray, PoseSnapshot], None]


class RenderWorker:
    """Renders the due cameras on its own thread from the newest poses; drops, never queues.

    ``render(name, link_pos, link_quat)`` draws one camera (a :class:`SceneViews`'s
    method); ``publish`` gets each image on the worker's thread. Each camera is due
    every ``1/rate`` s of sim time; a slot that passes while the worker is busy is
    skipped and counted. Use as a context manager or call ``start``/``close``.
    """

    def __init__(self, jobs: list[CameraJob], render: Callable[..., np.ndarray],
                 publish: Publish, on_error: Callable[[str], None] | None = None):
        for j in jobs:
            if not (j.rate > 0 and np.isfinite(j.rate)):
                raise ValueError(f"camera {j.name!r}: render rate must be > 0, got {j.rate}")
        self.jobs = list(jobs)
        self._render, self._publish = render, publish
        self._on_error = on_error
        self.stats = RenderStats(rendered={j.name: 0 for j in jobs},
                                 skipped={j.name: 0 for j in jobs})
        # cameras of one rate take turns: spread their first slots over one period
        self._next = {j.name: k / len(jobs) / j.rate for k, j in enumerate(jobs)}
        self._earliest = min(self._next.values(), default=np.inf)
        self._slot: PoseSnapshot | None = None
        self._cv = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.busy = False  # inside a render (tests and benches read it)
        self.views: Views | None = None

    @classmethod
    def for_views(cls, views: Views, publish: Publish,
                  on_error: Callable[[str], None] | None = None) -> RenderWorker:
        """A worker over every camera of ``views``."""
        w = cls(views.jobs, views.render, publish, on_error)
        w.views = views
        return w

    # ------------------------------------------------------------ the tick's side
    def offer(self, seq: int, sim_time: float, link_pos: np.ndarray,
              link_quat: np.ndarray) -> bool:
        """Hand over the newest poses (called by the tick; O(1), never waits on a render).

        Returns whether they were taken (False when no camera is due at ``sim_time``).
        """
        if sim_time + 1e-9 < self._earliest:
            return False
        snap = PoseSnapshot(int(seq), float(sim_time), np.array(link_pos, np.float64),
                            np.array(link_quat, np.float64))
        with self._cv:  # held only to swap the slot, never during a render
            self.stats.offered += 1
            if self._slot is not None:
                self.stats.replaced += 1
            self._slot = snap
            self._cv.notify()
        return True

    def pending(self) -> int:
        """Poses waiting for the worker: 0 or 1, however slow the renders are."""
        return int(self._slot is not None)

    # ------------------------------------------------------------ lifetime
    def start(self) -> RenderWorker:
        """Start the worker thread (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="twind-render", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Stop after the render in progress; nothing is published after this returns."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("render worker still busy after %.0f s; leaving it", timeout)
            self._thread = None

    def __enter__(self) -> RenderWorker:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ the worker's side
    def _due(self, t: float) -> list[CameraJob]:
        due = [j for j in self.jobs if t + 1e-9 >= self._next[j.name]]
        return sorted(due, key=lambda j: self._next[j.name])  # the most overdue first

    def _advance(self, j: CameraJob, t: float) -> None:
        period = 1.0 / j.rate
        late = int((t + 1e-9 - self._next[j.name]) // period)  # slots passed while busy
        self.stats.skipped[j.name] += late
        self._next[j.name] += (late + 1) * period
        self._earliest = min(self._next.values())

    def _run(self) -> None:
        snap: PoseSnapshot | None = None
        while True:
            with self._cv:
                while not self._stop and self._slot is None and (
                        snap is None or not self._due(snap.sim_time)):
                    self._cv.wait()
                if self._stop:
                    return
                if self._slot is not None:  # always the newest poses
                    snap, self._slot = self._slot, None
            due = self._due(snap.sim_time)
            if not due:
                continue
            j = due[0]  # one camera, then look for newer poses again
            self._advance(j, snap.sim_time)
            self.busy = True
            try:
                img = self._render(j.name, snap.link_pos, snap.link_quat)
                with self._cv:
                    if self._stop:
                        return
                self._publish(j, img, snap)
                self.stats.rendered[j.name] += 1
            except Exception as e:  # a render must never stop the others, nor the twin
                self.stats.failed += 1
                if self.stats.failed <= 3:
                    log.exception("render of %s failed", j.name)
                if self._on_error is not None:
                    self._on_error(f"render of {j.name} failed: {type(e).__name__}: {e}")
            finally:
                self.busy = False


__all__ = ["DEFAULT_VIEW_HZ", "CameraJob", "PoseSnapshot", "RenderStats", "RenderWorker",
           "SceneViews", "Views", "VirtualCameras", "private_device"]
