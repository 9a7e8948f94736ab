"""twind's Zenoh side: translate between the wire and the twin, nothing more.

Callbacks run on Zenoh's threads and only validate and enqueue; the tick thread
drains the inbox at the start of every tick, so the twin is mutated by one thread
and input can never stall or crash the loop. The tick's output is published and
fed to the recorder (a sink); pacing against a simulated world is the injected
``lockstep`` policy. Every Zenoh handle is declared on entering the server's
``with`` block and undeclared on leaving it.
"""

from __future__ import annotations

import importlib.metadata as md
import logging
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from typing import Any

import zenoh

from realissim.protocol.events import EventPublisher
from realissim.protocol.keys import SCHEMA_VERSION, Keys
from realissim.protocol.messages import (
    CameraFrame,
    CameraInfo,
    Message,
    ModeRequest,
    ProtocolError,
    RecordRequest,
    ResetRequest,
    RobotMeasured,
    Sync,
    Trajectory,
    reply,
)
from realissim.protocol.rate import RateLoop

from .describe import describe_scene
from .lockstep import FreeRun, Lockstep
from .record_paths import RecordPathError, resolve_record_path
from .recording import Recorder, RecordingError, new_recording_path
from .renders import CameraJob, PoseSnapshot, RenderWorker, Views
from .twin import CommandError, TickOutput, Twin

log = logging.getLogger("twind")

# How long a control query waits for the tick thread to take it (a first tick on a GPU
# can take longer while kernels load).
CONTROL_TIMEOUT_S = 2.0


def _version(pkg: str) -> str:
    try:
        return md.version(pkg)
    except md.PackageNotFoundError:
        return "not installed"


class TwinConflict(RuntimeError):
    """Another twind already serves this twin name on the same Zenoh network."""


def instance_id() -> str:
    """This process's liveliness id: host and pid, as one key chunk."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


class TwinServer:
    """Serves one Twin on a Zenoh session at a fixed rate; use as a context manager."""

    def __init__(self, twin: Twin, session: zenoh.Session, keys: Keys, rate: float,
                 backend: str = "mujoco", device: str = "cpu", record_dir: str | None = None,
                 lockstep: Lockstep | None = None, views: Views | None = None,
                 record_frames: bool = False):
        self.twin, self.session, self.keys = twin, session, keys
        self.loop = RateLoop(rate)
        self.backend, self.device = backend, device
        self.inbox: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self.stop_event = threading.Event()
        self.started = time.time()
        self.presence: dict[str, bool] = {}
        self._scope: ExitStack | None = None
        self.last_timing: dict[str, float] = {}
        self.record_dir = record_dir or "recordings"
        self.recorder: Recorder | None = None
        # a lockstep twin's corrector judges frames by sim time (cli.py builds it with SimClock)
        self.pacing: Lockstep | FreeRun = lockstep or FreeRun()
        # the render worker (virtual cameras, views of real ones) runs beside the tick
        self.renders = (RenderWorker.for_views(views, self.publish_render, self.render_failed)
                        if views is not None and views.jobs else None)
        self._render_pubs: dict[str, Any] = {}
        self._record_frames = False
        self._rec_subs: list[Any] = []  # events: declared while recording
        self.record_frames = record_frames  # every recording holds camera frames (--record-frames)
        self._last_state: bytes | None = None
        self.ident = instance_id()

    # ------------------------------------------------------------ wiring
    def __enter__(self) -> TwinServer:
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def open(self) -> None:
        """Refuse to start beside a twind of the same name, then declare every handle."""
        others = self._other_twinds()
        if others:
            raise TwinConflict(f"another twind already serves rs/{self.keys.twin} ({others[0]}); "
                               "stop it or choose another name with --twin")
        s, k = self.session, self.keys
        cc = zenoh.CongestionControl
        scope = ExitStack()
        self._scope = scope

        def declare(handle):
            scope.callback(_undeclare, handle)
            return handle

        self.pub_state = declare(s.declare_publisher(k.state, congestion_control=cc.DROP))
        self.pub_q = declare(s.declare_publisher(k.robot_q, express=True,
                                                 congestion_control=cc.BLOCK,
                                                 priority=zenoh.Priority.REAL_TIME))
        self.pub_sync = declare(s.declare_publisher(k.sync, congestion_control=cc.DROP))
        self.events = EventPublisher(s, k, "twind", log)
        scope.callback(self.events.close)  # reports what a flood left suppressed, undeclares
        # commands and frames through ONE subscriber: Zenoh runs the callbacks of different
        # subscribers on different threads, so a trajectory sent before a frame could be
        # seen after it, and a lockstep tick would take it a tick late (not repeatable)
        declare(s.declare_subscriber(f"{k.root}/c$*/**", self._on_input,
                                     allowed_origin=zenoh.Locality.REMOTE))
        # the follower's measurement of the real arm: the correction draws the arm there
        declare(s.declare_subscriber(k.robot_measured, self._on_measured))
        declare(s.declare_queryable(k.scene, self._on_scene))
        declare(s.declare_queryable(k.info, self._on_info))
        declare(s.declare_queryable(k.ctl_reset, self._on_reset))
        declare(s.declare_queryable(k.ctl_mode, self._on_mode))
        declare(s.declare_queryable(k.ctl_record, self._on_record))
        declare(s.liveliness().declare_token(k.alive("twind", self.ident)))
        declare(s.liveliness().declare_subscriber(k.alive_all, self._on_presence, history=True))
        if self.renders is not None:
            for j in self.renders.jobs:  # declared here: the worker thread only puts
                key = k.render(j.name) if j.kind == "render" else k.view(j.name)
                self._render_pubs[j.name] = declare(s.declare_publisher(
                    key, congestion_control=cc.DROP))
            self.renders.start()
            scope.callback(self.renders.close)  # stopped before its publishers go

    def _other_twinds(self, timeout: float = 0.3) -> list[str]:
        try:
            replies = self.session.liveliness().get(f"{self.keys.root}/alive/twind/*",
                                                    timeout=timeout)
            return [str(r.ok.key_expr) for r in replies if r.ok is not None]
        except Exception as e:  # a session without liveliness support: nothing to compare
            log.debug("liveliness query failed: %s", e)
            return []

    def event(self, kind: str, reason: str, source: str = "", level: str = "info",
              **detail: Any) -> None:
        """Publish an event and log it (both rate-limited: see protocol.events)."""
        self.events.event(kind, reason, level, source=source or None, **detail)

    def _reject(self, source: str, err: Exception) -> None:
        self.event("rejected", str(err), source, "warning")

    def _parse(self, cls: type[Message], sample: zenoh.Sample) -> Any:
        try:
            return cls.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self._reject(str(sample.key_expr), e)
            return None

    # ------------------------------------------------------------ subscribers
    def _on_input(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == self.keys.cmd_trajectory:
            self._on_trajectory(sample)
        elif key.endswith("/rgb"):
            self._on_frame(sample)
        elif key.endswith("/info"):
            self._on_camera_info(sample)

    def _on_trajectory(self, sample: zenoh.Sample) -> None:
        t = self._parse(Trajectory, sample)
        if t is not None:
            raw = sample.payload.to_bytes()

            def job() -> None:
                self.twin.apply_trajectory(t)
                if self.recorder is not None:
                    self.recorder.write_command(raw)

            self.inbox.put(job)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        cam = self.keys.camera_from_key(str(sample.key_expr))
        f = self._parse(CameraFrame, sample)
        if f is None or cam is None:
            return
        try:  # decoded and validated here, off the tick: a bad frame never reaches it
            self.twin.frames.accept(cam, f, time.time())
        except ProtocolError as e:
            self._reject(str(sample.key_expr), e)
            return
        if self._record_frames:
            raw = sample.payload.to_bytes()

            def job() -> None:
                if self.recorder is not None:
                    self.recorder.write_frame(cam, raw)

            self.inbox.put(job)

    def _on_recorded(self, sample: zenoh.Sample) -> None:
        rec = self.recorder
        if rec is not None:  # the recorder only queues: safe from a Zenoh thread
            rec.write("events", sample.payload.to_bytes())

    def _on_measured(self, sample: zenoh.Sample) -> None:
        m = self._parse(RobotMeasured, sample)
        if m is None:
            return
        rec = self.recorder
        if rec is not None:
            rec.write("robot/measured", sample.payload.to_bytes())
        self.inbox.put(lambda: self.twin.apply_measured(m))

    def _on_camera_info(self, sample: zenoh.Sample) -> None:
        cam = self.keys.camera_from_key(str(sample.key_expr))
        info = self._parse(CameraInfo, sample)
        if info is None or cam is None:
            return
        raw = sample.payload.to_bytes()

        def job() -> None:
            if self.recorder is not None:
                self.recorder.write_camera_info(cam, raw)
            corrector = self.twin.corrector
            reason = corrector.set_calibration(cam, info) if corrector is not None else None
            views = self.renders.views if self.renders is not None else None
            if not reason and views is not None:  # the dashboard's view lines up with the frames
                reason = views.set_calibration(cam, info.K, info.T_world_cam, info.width,
                                               info.height)
            if reason:
                self._reject(str(sample.key_expr), ProtocolError(reason))

        self.inbox.put(job)

    def _on_presence(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        if self.presence.get(key) != alive:
            self.presence[key] = alive
            who = key.split("/alive/", 1)[-1]
            if who != f"twind/{self.ident}":  # its own token: "twind started" said it
                # a client leaving is its normal exit; what went wrong it reports itself
                self.event("presence", f"{who} {'joined' if alive else 'left'}", who,
                           alive=alive)

    # ------------------------------------------------------------ queryables
    def _answer(self, query: zenoh.Query, payload: bytes) -> None:
        try:
            query.reply(query.key_expr, payload)
        except Exception as e:
            log.debug("query reply failed: %s", e)

    def _on_scene(self, query: zenoh.Query) -> None:
        self._answer(query, reply(True, **describe_scene(self.twin.scene).to_fields()))

    def _on_info(self, query: zenoh.Query) -> None:
        self._answer(query, reply(True, **self.info()))

    def _apply_in_tick(self, query: zenoh.Query, cls: type[Message],
                       apply: Callable[[Any], dict]) -> None:
        """Validate a control query, run it in the tick thread, answer with the outcome."""
        try:
            body = query.payload.to_bytes() if query.payload is not None else None
            if body is None:
                raise ProtocolError(f"{cls.KIND}: query needs a msgpack payload")
            req = cls.decode(body)
        except ProtocolError as e:
            self._reject(str(query.key_expr), e)
            self._answer(query, reply(False, reason=str(e)))
            return
        done = threading.Event()
        result: dict = {}
        # "pending" until the tick thread takes the job; a request that times out while
        # pending is withdrawn (its "not applied" answer stays true), one already running
        # is waited for and answered with what it did
        state = ["pending"]
        lock = threading.Lock()

        def job() -> None:
            with lock:
                if state[0] == "withdrawn":
                    return
                state[0] = "running"
            try:
                result.update(apply(req))
                result["ok"] = True
            except CommandError as e:
                self._reject(str(query.key_expr), e)
                result.update(ok=False, reason=str(e))
            finally:
                done.set()

        self.inbox.put(job)
        if not done.wait(CONTROL_TIMEOUT_S):
            with lock:
                if state[0] == "pending":
                    state[0] = "withdrawn"
            if state[0] == "withdrawn":
                result.update(ok=False, reason="twin did not take the request within "
                              f"{CONTROL_TIMEOUT_S:g} s: not applied")
            else:
                done.wait()
        ok = result.pop("ok", False)
        self._answer(query, reply(ok, **result))

    def _on_reset(self, query: zenoh.Query) -> None:
        def apply(req: ResetRequest) -> dict:
            seq = self.twin.seq  # the last state published before the reset
            self.twin.apply_reset(req)
            return {"seq": seq, **self.twin.pose()}

        self._apply_in_tick(query, ResetRequest, apply)

    def _on_mode(self, query: zenoh.Query) -> None:
        def apply(req: ModeRequest) -> dict:
            if self.twin.apply_mode(req):
                self.event("mode", f"mode is now {req.mode}", "ctl/mode", mode=req.mode)
            return {"mode": self.twin.mode}

        self._apply_in_tick(query, ModeRequest, apply)

    def _on_record(self, query: zenoh.Query) -> None:
        def apply(req: RecordRequest) -> dict:
            if req.action == "start":
                return self.start_recording(req.path or None, req.note,
                                            req.with_frames or self.record_frames)
            if req.action == "stop":
                return self.stop_recording(req.success, req.note)
            return self.recorder.status() if self.recorder else {"recording": False}

        self._apply_in_tick(query, RecordRequest, apply)

    def start_recording(self, path: str | None = None, note: str = "",
                        with_frames: bool = False) -> dict:
        """Start a new MCAP file inside the record folder (closing any open one as unlabelled).

        ``path``: a file name (``name.mcap``) or sub-folder name inside the record folder,
        or empty for a fresh name; anything else is refused before the running
        recording is touched. Runs in the tick thread.
        """
        try:
            target = resolve_record_path(  # unnamed: <scene>-<date>-<time>.mcap
                self.record_dir, path, lambda d: new_recording_path(d, self.twin.scene.name))
        except (RecordPathError, RecordingError, OSError) as e:
            raise CommandError(f"ctl/record: cannot start: {e}") from None
        if self.recorder is not None:
            self.stop_recording(None, "superseded by a new recording")
        try:
            pose = self.twin.pose()
            self.recorder = Recorder(target, self.twin.scene, {
                "operator_note": note, "twin": self.keys.twin, "backend": self.backend,
                "start_q": pose["q"].tolist(), "start_body_pos": pose["body_pos"].tolist(),
                "start_body_quat": pose["body_quat"].tolist()},
                start_time=self.twin.sim_time())
        except (RecordingError, OSError) as e:
            raise CommandError(f"ctl/record: cannot start: {e}") from None
        self._record_frames = with_frames
        if not self._rec_subs:  # only while recording
            self._rec_subs = [self.session.declare_subscriber(self.keys.events,
                                                              self._on_recorded)]
        self.event("record", f"recording to {self.recorder.path}", "ctl/record",
                   path=str(self.recorder.path))
        return self.recorder.status()

    def stop_recording(self, success: bool | None = None, note: str = "") -> dict:
        """Finish the open recording; runs in the tick thread."""
        if self.recorder is None:
            raise CommandError("ctl/record: no recording in progress")
        rec, self.recorder = self.recorder, None
        self._record_frames = False
        for h in self._rec_subs:
            _undeclare(h)
        self._rec_subs = []
        summary = rec.close(success=success, note=note)
        self.event("record", f"recording finished: {summary['path']} "
                   f"({summary['states']} states)", "ctl/record", **{
                       k: v for k, v in summary.items() if k in ("path", "states", "dropped")})
        return summary

    # ------------------------------------------------------------ static data
    def info(self) -> dict:
        """Versions and configuration of this daemon."""
        return {"schema": SCHEMA_VERSION, "twin": self.keys.twin, "scene": self.twin.scene.name,
                "scene_hash": self.twin.scene.hash, "rate": self.loop.rate,
                "backend": self.backend, "device": self.device, "mode": self.twin.mode,
                "seq": self.twin.seq, "sim_time": self.twin.sim_time(),
                "lockstep": self.pacing.lag, "uptime_s": time.time() - self.started,
                "overruns": self.loop.overruns, "id": self.ident,
                "starts": 0 if self.twin.starts is None else int(self.twin.starts.nworld),
                "renders": self.renders.stats.as_dict() if self.renders is not None else None,
                "versions": {p: _version(p) for p in ("realissim", "eclipse-zenoh", "mujoco",
                                                       "mujoco-warp", "warp-lang", "numpy")}}

    # ------------------------------------------------------------ the loop
    def _drain(self) -> None:
        while True:
            try:
                job = self.inbox.get_nowait()
            except queue.Empty:
                return
            try:
                job()
            except Exception as e:  # a command must never stop the tick
                log.exception("command failed")
                self.event("error", f"command failed: {type(e).__name__}: {e}", level="error")

    def _republish(self) -> None:
        if self._last_state is not None:
            self.pub_state.put(self._last_state)
        # a lockstep wait can last seconds: a flood's report must not wait for the next tick
        self.events.flush()

    def _pace(self) -> None:
        """Lockstep: hold the tick until the simulated world has caught up with the twin."""
        if isinstance(self.pacing, FreeRun):
            return
        ok = self.pacing.wait(lambda: self.twin.frames_ready(self.pacing.lag), self._drain,
                              self.stop_event, self._republish)
        if not ok:
            self.event("warning", f"lockstep: no fresh frames within {self.pacing.timeout:g} s "
                       f"at sim time {self.twin.sim_time():.3f}; ticking without them",
                       "twind", "warning")

    def publish_initial(self) -> None:
        """Publish the state before the first tick (seq 0), so a lockstep world sees the clock."""
        out = self.twin.tick_preview()
        self._publish(out)

    def tick_once(self) -> None:
        """One tick: (lockstep wait), drain input, advance the twin, publish, record."""
        self._pace()
        t0 = time.perf_counter()
        self._drain()
        t1 = time.perf_counter()
        out = self.twin.tick()
        t2 = time.perf_counter()
        state, sync = self._publish(out, t0, t1, t2)
        if self.recorder is not None:
            self.recorder.write_state(state, out.state.sim_time)
            self.recorder.write_sync(sync)
        for w in out.warnings:
            self.event("warning", w, "twind", "warning")
        if self.renders is not None and out.link_pos is not None:
            # hands the poses over and returns: the worker renders at its own pace
            self.renders.offer(out.state.seq, out.state.sim_time, out.link_pos, out.link_quat)
        self.events.flush()  # after a flood of bad input: how many events were suppressed
        self.last_timing = out.timing

    def _publish(self, out: TickOutput, t0: float | None = None, t1: float | None = None,
                 t2: float | None = None) -> tuple[bytes, bytes]:
        state = out.state.encode()
        self.pub_q.put(out.robot_q.encode())
        self.pub_state.put(state)
        self._last_state = state
        t3 = time.perf_counter()
        timing = out.timing
        if t0 is not None:
            timing.update(inbox=(t1 - t0) * 1e3, publish=(t3 - t2) * 1e3)
        lp = self.loop
        sync = Sync(out.state.seq, time.time(), lp.period * 1e3,
                    (t3 - t0) * 1e3 if t0 is not None else 0.0, timing, lp.overruns,
                    out.cameras, out.wrenches).encode()
        self.pub_sync.put(sync)
        return state, sync

    def publish_render(self, job: CameraJob, img, snap: PoseSnapshot) -> None:
        """Put one image of the render worker (called on its thread) on its key."""
        pub = self._render_pubs.get(job.name)
        if pub is None or self._scope is None:
            return  # closing
        pub.put(CameraFrame.from_image(img, snap.seq, time.time(), sim_time=snap.sim_time,
                                       state_seq=snap.seq).encode())

    def render_failed(self, reason: str) -> None:
        """A render worker error as an event (rate-limited like every event)."""
        self.event("error", reason, "twind/render", "error")

    def run(self, duration: float | None = None) -> None:
        """Tick at the fixed rate until stopped (signal, ``stop()``) or ``duration`` s."""
        if self._scope is None:
            raise RuntimeError("TwinServer.run outside its `with` block (call open() first)")
        cfg = getattr(self.twin.corrector, "cfg", None)
        iters = getattr(cfg, "iterations", None)
        how = (f"visual correction {iters} iterations per frame"
               + (", pipelined (a frame acts one tick later)" if cfg.pipelined else "")
               if iters is not None and self.twin.mode == "online" else "no visual correction")
        self.event("info", f"twind started: scene {self.twin.scene.name}, "
                   f"{self.loop.rate:g} Hz, backend {self.backend}, {how}", "twind")
        self.publish_initial()
        end = None if duration is None else time.perf_counter() + duration
        self.loop.run(self.tick_once, self.stop_event,
                      lambda: end is not None and time.perf_counter() >= end,
                      on_error=self._tick_error)

    def _tick_error(self, e: Exception) -> None:
        log.exception("tick failed")
        self.event("error", f"tick failed: {type(e).__name__}: {e}", "twind", "error")

    def stop(self) -> None:
        """Ask the loop to finish after the current tick."""
        self.stop_event.set()

    def close(self) -> None:
        """Finish any recording, undeclare everything; the caller closes the session."""
        if self._scope is None:
            return
        self.event("info", "twind stopping", "twind")
        if self.recorder is not None:
            self.stop_recording(None, "twind stopped")
        scope, self._scope = self._scope, None
        self._render_pubs.clear()
        scope.close()


def _undeclare(handle: Any) -> None:
    try:
        handle.undeclare()
    except Exception as e:  # an already closed session has undeclared it
        log.debug("undeclare failed: %s", e)


__all__ = ["TwinConflict", "TwinServer"]
