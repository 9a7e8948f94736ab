"""twind's Zenoh side: subscribers validate input into an inbox, the tick publishes.

Callbacks run on Zenoh's threads and only validate and enqueue; the tick thread
drains the inbox at the start of every tick, so the twin is mutated by one thread
and input can never stall or crash the loop.
"""

from __future__ import annotations

import importlib.metadata as md
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from realissim.protocol.keys import SCHEMA_VERSION, Keys
from realissim.protocol.messages import (
    CameraFrame,
    CameraInfo,
    Event,
    Message,
    ModeRequest,
    ProtocolError,
    RecordRequest,
    ResetRequest,
    Sync,
    Trajectory,
    reply,
)

from .describe import describe_scene
from .loop import RateLoop
from .recording import Recorder, RecordingError, new_recording_path
from .twin import CommandError, Twin

log = logging.getLogger("twind")


def _version(pkg: str) -> str:
    try:
        return md.version(pkg)
    except md.PackageNotFoundError:
        return "not installed"


class EventLimiter:
    """At most ``rate`` events per second; the rest are counted and reported later."""

    def __init__(self, rate: float = 50.0):
        self.rate, self.tokens, self.last, self.suppressed = rate, rate, time.monotonic(), 0

    def allow(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.rate, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        self.suppressed += 1
        return False


class TwinServer:
    """Serves one Twin on a Zenoh session at a fixed rate."""

    def __init__(self, twin: Twin, session: zenoh.Session, keys: Keys, rate: float,
                 backend: str = "mujoco", device: str = "cpu", record_dir: str | None = None,
                 lockstep: float | None = None, renders=None):
        self.twin, self.session, self.keys = twin, session, keys
        self.loop = RateLoop(rate)
        self.backend, self.device = backend, device
        self.inbox: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self.stop_event = threading.Event()
        self.started = time.time()
        self.presence: dict[str, bool] = {}
        self._limiter = EventLimiter()
        self._ev_lock = threading.Lock()
        self._declared: list[Any] = []
        self.last_timing: dict[str, float] = {}
        self.record_dir = record_dir or "recordings"
        self.recorder: Recorder | None = None
        # lockstep: before each tick wait (up to LOCKSTEP_WAIT_S) until every real camera
        # has a frame no older than this many seconds of sim time
        self.lockstep = lockstep
        self.renders = renders  # VirtualCameras or None
        self._render_pubs: dict[str, Any] = {}
        if lockstep is not None and twin.corrector is not None:
            twin.corrector.sim_clock = True
        self._record_frames = False
        self._declare()

    # ------------------------------------------------------------ wiring
    def _declare(self) -> None:
        s, k = self.session, self.keys
        cc = zenoh.CongestionControl
        self.pub_state = s.declare_publisher(k.state, congestion_control=cc.DROP)
        self.pub_q = s.declare_publisher(k.robot_q, express=True, congestion_control=cc.BLOCK,
                                         priority=zenoh.Priority.REAL_TIME)
        self.pub_sync = s.declare_publisher(k.sync, congestion_control=cc.DROP)
        self.pub_events = s.declare_publisher(k.events, congestion_control=cc.BLOCK)
        self._declared += [self.pub_state, self.pub_q, self.pub_sync, self.pub_events]
        self._declared.append(s.declare_subscriber(k.cmd_trajectory, self._on_trajectory))
        self._declared.append(s.declare_subscriber(k.camera_rgb_all, self._on_frame))
        self._declared.append(s.declare_subscriber(k.camera_info_all, self._on_camera_info))
        self._declared.append(s.declare_queryable(k.scene, self._on_scene))
        self._declared.append(s.declare_queryable(k.info, self._on_info))
        self._declared.append(s.declare_queryable(k.ctl_reset, self._on_reset))
        self._declared.append(s.declare_queryable(k.ctl_mode, self._on_mode))
        self._declared.append(s.declare_queryable(k.ctl_record, self._on_record))
        self._declared.append(s.liveliness().declare_token(k.alive("twind")))
        self._declared.append(s.liveliness().declare_subscriber(k.alive_all, self._on_presence,
                                                                history=True))

    def event(self, kind: str, reason: str, source: str = "", level: str = "info",
              **detail: Any) -> None:
        """Publish an event and log it (rate-limited so a flood cannot stall anything)."""
        getattr(log, "warning" if level in ("warning", "error") else "info")(
            "%s: %s%s", kind, f"[{source}] " if source else "", reason)
        with self._ev_lock:
            if not self._limiter.allow():
                return
            if self._limiter.suppressed:
                detail["suppressed_before"] = self._limiter.suppressed
                self._limiter.suppressed = 0
        try:
            self.pub_events.put(Event(kind, reason, source, level, time.time(), detail).encode())
        except Exception as e:  # a closing session must not take the tick down
            log.debug("event publish failed: %s", e)

    def _reject(self, source: str, err: Exception) -> None:
        self.event("rejected", str(err), source, "warning")

    def _parse(self, cls: type[Message], sample: zenoh.Sample) -> Any:
        try:
            return cls.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self._reject(str(sample.key_expr), e)
            return None

    # ------------------------------------------------------------ subscribers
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
        try:
            c = self.twin.scene.camera(cam)
        except KeyError:
            self._reject(str(sample.key_expr), ProtocolError(
                f"camera/rgb: unknown camera {cam!r} (scene cameras: "
                f"{[c.name for c in self.twin.scene.cameras if c.real]})"))
            return
        if not c.real:
            self._reject(str(sample.key_expr),
                         ProtocolError(f"camera/rgb: camera {cam!r} is virtual in this scene"))
            return
        if (f.width, f.height) != (c.width, c.height):
            self._reject(str(sample.key_expr), ProtocolError(
                f"camera/rgb: frame is {f.width}x{f.height}, camera {cam!r} is "
                f"{c.width}x{c.height}"))
            return
        raw = sample.payload.to_bytes() if self._record_frames else None

        def job() -> None:
            self.twin.apply_frame(cam, f)
            if raw is not None and self.recorder is not None:
                self.recorder.write_frame(cam, raw)

        self.inbox.put(job)

    def _on_camera_info(self, sample: zenoh.Sample) -> None:
        cam = self.keys.camera_from_key(str(sample.key_expr))
        info = self._parse(CameraInfo, sample)
        if info is None or cam is None:
            return

        def job() -> None:
            calibrate = getattr(self.twin.corrector, "set_calibration", None)
            reason = calibrate(cam, info) if calibrate is not None else None
            if reason:
                self._reject(str(sample.key_expr), ProtocolError(reason))

        self.inbox.put(job)

    def _on_presence(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        if self.presence.get(key) != alive:
            self.presence[key] = alive
            who = key.split("/alive/", 1)[-1]
            self.event("presence", f"{who} {'joined' if alive else 'left'}", who,
                       "info" if alive else "warning", alive=alive)

    # ------------------------------------------------------------ queryables
    def _answer(self, query: zenoh.Query, payload: bytes) -> None:
        try:
            query.reply(query.key_expr, payload)
        except Exception as e:
            log.debug("query reply failed: %s", e)

    def _query_body(self, query: zenoh.Query) -> bytes | None:
        return query.payload.to_bytes() if query.payload is not None else None

    def _on_scene(self, query: zenoh.Query) -> None:
        self._answer(query, reply(True, **describe_scene(self.twin.scene).to_fields()))

    def _on_info(self, query: zenoh.Query) -> None:
        self._answer(query, reply(True, **self.info()))

    def _apply_in_tick(self, query: zenoh.Query, cls: type[Message],
                       apply: Callable[[Any], dict]) -> None:
        """Validate a control query, run it in the tick thread, answer with the outcome."""
        body = self._query_body(query)
        try:
            if body is None:
                raise ProtocolError(f"{cls.KIND}: query needs a msgpack payload")
            req = cls.decode(body)
        except ProtocolError as e:
            self._reject(str(query.key_expr), e)
            self._answer(query, reply(False, reason=str(e)))
            return
        done = threading.Event()
        result: dict = {}

        def job() -> None:
            try:
                result.update(apply(req))
                result["ok"] = True
            except CommandError as e:
                self._reject(str(query.key_expr), e)
                result.update(ok=False, reason=str(e))
            done.set()

        self.inbox.put(job)
        if not done.wait(2.0):
            result.update(ok=False, reason="twin did not apply the request within 2 s")
        ok = result.pop("ok", False)
        self._answer(query, reply(ok, **result))

    def _on_reset(self, query: zenoh.Query) -> None:
        def apply(req: ResetRequest) -> dict:
            self.twin.apply_reset(req)
            st = self.twin.physics.state()
            return {"seq": self.twin.seq, "q": st.q[0], "body_pos": st.body_pos[0],
                    "body_quat": st.body_quat[0]}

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
                return self.start_recording(req.path or None, req.note, req.with_frames)
            if req.action == "stop":
                return self.stop_recording(req.success, req.note)
            return self.recorder.status() if self.recorder else {"recording": False}

        self._apply_in_tick(query, RecordRequest, apply)

    def start_recording(self, path: str | None = None, note: str = "",
                        with_frames: bool = False) -> dict:
        """Start a new MCAP file (closing any open one as unlabelled); runs in the tick thread."""
        if self.recorder is not None:
            self.stop_recording(None, "superseded by a new recording")
        try:
            target = path if path and path.endswith(".mcap") else new_recording_path(
                path or self.record_dir)
            st = self.twin.physics.state()
            self.recorder = Recorder(target, self.twin.scene, {
                "operator_note": note, "twin": self.keys.twin, "backend": self.backend,
                "start_q": st.q[0].tolist(), "start_body_pos": st.body_pos[0].tolist(),
                "start_body_quat": st.body_quat[0].tolist()},
                start_time=self.twin.sim_time())
        except (RecordingError, OSError) as e:
            raise CommandError(f"ctl/record: cannot start: {e}") from None
        self._record_frames = with_frames
        self.event("record", f"recording to {self.recorder.path}", "ctl/record",
                   path=str(self.recorder.path))
        return self.recorder.status()

    def stop_recording(self, success: bool | None = None, note: str = "") -> dict:
        """Finish the open recording; runs in the tick thread."""
        if self.recorder is None:
            raise CommandError("ctl/record: no recording in progress")
        rec, self.recorder = self.recorder, None
        self._record_frames = False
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
                "seq": self.twin.seq, "uptime_s": time.time() - self.started,
                "overruns": self.loop.overruns,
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

    LOCKSTEP_WAIT_S = 5.0

    def _frames_ready(self) -> bool:
        assert self.lockstep is not None
        need = self.twin.sim_time() - self.lockstep - 1e-9
        frames = self.twin.frames
        return all(c.name in frames and frames[c.name].sim_time >= need
                   for c in self.twin.scene.cameras if c.real)

    def _wait_for_frames(self) -> None:
        """Lockstep: hold the tick until the stand-in world has caught up with the twin."""
        end = time.monotonic() + self.LOCKSTEP_WAIT_S
        while not self.stop_event.is_set():
            self._drain()
            if self.twin.mode != "online" or self._frames_ready():
                return
            if time.monotonic() > end:
                self.event("warning", f"lockstep: no fresh frames within "
                           f"{self.LOCKSTEP_WAIT_S:g} s at sim time {self.twin.sim_time():.3f}; "
                           "ticking without them", "twind", "warning")
                return
            time.sleep(0.002)

    def tick_once(self) -> None:
        """One tick: drain input, advance the twin, publish."""
        if self.lockstep is not None:
            self._wait_for_frames()
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        self._drain()
        t1 = time.perf_counter()
        out = self.twin.tick(timing)
        t2 = time.perf_counter()
        state = out.state.encode()
        self.pub_q.put(out.robot_q.encode())
        self.pub_state.put(state)
        t3 = time.perf_counter()
        timing.update(inbox=(t1 - t0) * 1e3, publish=(t3 - t2) * 1e3)
        lp = self.loop
        wrenches = {n: self.twin.wrench[0, i] for i, n in enumerate(self.twin.body_names)}
        sync = Sync(out.state.seq, time.time(), lp.period * 1e3, (t3 - t0) * 1e3, timing,
                    lp.overruns, out.cameras, wrenches).encode()
        self.pub_sync.put(sync)
        if self.recorder is not None:
            self.recorder.write_state(state, out.state.sim_time)
            self.recorder.write_sync(sync)
        if self.renders is not None:
            self._publish_renders(out.state)
        self.last_timing = timing

    def _publish_renders(self, state) -> None:
        due = self.renders.due(state.seq)
        if not due:
            return
        lpos, lquat = self.twin.physics.link_poses()
        for cam in due:
            img = self.renders.render(cam, lpos[0], lquat[0])
            pub = self._render_pubs.get(cam)
            if pub is None:
                pub = self.session.declare_publisher(
                    self.keys.render(cam), congestion_control=zenoh.CongestionControl.DROP)
                self._render_pubs[cam] = pub
                self._declared.append(pub)
            pub.put(CameraFrame.from_image(img, state.seq, time.time(),
                                           sim_time=state.sim_time,
                                           state_seq=state.seq).encode())

    def run(self, duration: float | None = None) -> None:
        """Tick at the fixed rate until stopped (signal, ``stop()``) or ``duration`` s."""
        self.event("info", f"twind started: scene {self.twin.scene.name}, "
                   f"{self.loop.rate:g} Hz, backend {self.backend}", "twind")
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
        self.event("info", "twind stopping", "twind")
        if self.recorder is not None:
            self.stop_recording(None, "twind stopped")
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:
                pass
        self._declared.clear()


__all__ = ["TwinServer"]
