"""The grabber as a library: capture thread -> one-slot handoff -> publishing thread.

The capture thread owns the device: it opens it (retrying with backoff while it is
absent), reads frames as fast as the camera delivers them and drops each one into
a :class:`LatestSlot`. The publishing thread takes the newest frame, encodes it
and puts it on Zenoh with ``CongestionControl.DROP``. Neither waits for the other:
a slow network or encoder costs dropped frames (counted, logged, and reported in
an ``events`` message), never latency or memory, and never stalls the camera.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import zenoh

from realissim.protocol.events import EventPublisher
from realissim.protocol.keys import Keys, check_name
from realissim.protocol.messages import ENCODINGS, CameraFrame, CameraInfo

from .base import CameraConfigError, CameraError, CameraSource, EndOfStream
from .calib import Calibration, resolve_info
from .slot import LatestSlot

log = logging.getLogger("realissim.camera")
CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}


class CameraWire:
    """The Zenoh side of one or more cameras: rgb and info publishers, events, liveliness.

    Every camera publishes through it: the grabbers of real devices, replay, and the
    lab's rendered cameras. ``events`` shares a process's publisher (else one is made).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, names: Iterable[str],
                 congestion: str = "drop", source: str = "camera",
                 events: EventPublisher | None = None):
        if congestion not in CONGESTION:
            raise ValueError(f"congestion must be one of {list(CONGESTION)}, got {congestion!r}")
        self.keys, self.source = keys, source
        self.names = [check_name(n, "camera name") for n in names]
        cc = CONGESTION[congestion]
        # Frames go out express (no batching delay) and are dropped, not queued, when the
        # link is congested; infos and events are small and must arrive: they may block.
        self._rgb = {n: session.declare_publisher(keys.camera_rgb(n), express=True,
                                                  congestion_control=cc) for n in self.names}
        self._info = {n: session.declare_publisher(keys.camera_info(n)) for n in self.names}
        self._own_events = events is None
        self.events = events or EventPublisher(session, keys, source, log)
        self._tokens = [session.liveliness().declare_token(keys.alive("camera", n))
                        for n in self.names]

    def frame(self, name: str, payload: bytes) -> float:
        """Publish an encoded CameraFrame; returns the seconds ``put`` took."""
        t0 = time.perf_counter()
        try:
            self._rgb[name].put(payload)
        except Exception as e:  # a closing session must not kill the thread
            log.debug("%s: frame put failed: %s", name, e)
        return time.perf_counter() - t0

    def info(self, name: str, info: CameraInfo) -> None:
        """Publish a CameraInfo."""
        try:
            self._info[name].put(info.encode())
        except Exception as e:
            log.debug("%s: info put failed: %s", name, e)

    def has_subscribers(self) -> bool:
        """Whether every camera's rgb key has a matching subscriber now."""
        return all(p.matching_status.matching for p in self._rgb.values())

    def events_matched(self) -> bool:
        """Whether a subscriber of ``events`` is known to this session yet."""
        return self.events.matched()

    def event(self, kind: str, reason: str, level: str = "info", **detail: Any) -> None:
        """Log ``reason`` and publish it as an Event on ``events`` (both rate-limited)."""
        self.events.event(kind, reason, level, **detail)

    def close(self) -> None:
        """Undeclare everything (the liveliness tokens last, so presence ends with us)."""
        if self._own_events:
            self.events.close()
        for h in [*self._rgb.values(), *self._info.values(), *self._tokens]:
            try:
                h.undeclare()
            except Exception as e:
                log.debug("undeclare failed: %s", e)


@dataclass
class GrabberConfig:
    """How one camera is published; see ``realissim-camera --help``."""

    name: str
    encoding: str = "rgb8"
    jpeg_quality: int = 90
    info_period_s: float = 1.0
    log_period_s: float = 5.0
    backoff_min_s: float = 0.25
    backoff_max_s: float = 5.0
    outage_event_s: float = 10.0  # while a camera stays away, an event this often at most
    calibration: Calibration = field(default_factory=Calibration)

    def __post_init__(self) -> None:
        check_name(self.name, "camera name")
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {list(ENCODINGS)}, got {self.encoding!r}")
        if isinstance(self.jpeg_quality, bool) or not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"jpeg quality must lie in 1..100, got {self.jpeg_quality}")
        for what in ("info_period_s", "log_period_s", "backoff_min_s", "backoff_max_s",
                     "outage_event_s"):
            if not getattr(self, what) > 0:
                raise ValueError(f"{what} must be > 0, got {getattr(self, what)}")
        if self.backoff_max_s < self.backoff_min_s:
            raise ValueError("backoff_max_s must be >= backoff_min_s")


@dataclass
class GrabberStats:
    """Counters the grabber logs and tests read (written by its two threads)."""

    captured: int = 0  # frames read from the device
    published: int = 0  # frames handed to Zenoh
    dropped: int = 0  # frames replaced in the slot before the publisher took them
    read_failures: int = 0
    open_failures: int = 0
    reconnects: int = 0  # times the device came back after a failure
    infos: int = 0
    put_s_max: float = 0.0
    put_s_sum: float = 0.0
    encode_s_sum: float = 0.0
    last_seq: int = -1  # seq of the last published frame
    size: tuple[int, int] | None = None  # (width, height) of the last frame


def encode_frame(img: np.ndarray, seq: int, stamp: float, encoding: str,
                 jpeg_quality: int = 90, sim_time: float = -1.0) -> bytes:
    """A CameraFrame payload of an (H, W, 3) uint8 RGB image (``sim_time``: lockstep worlds)."""
    h, w = img.shape[:2]
    if encoding == "rgb8":
        data = np.ascontiguousarray(img, dtype=np.uint8).tobytes()
        return CameraFrame(seq, stamp, w, h, data, "rgb8", sim_time).encode()
    ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise CameraError(f"JPEG encoding of a {w}x{h} frame failed")
    return CameraFrame(seq, stamp, w, h, buf.tobytes(), "jpeg", sim_time).encode()


class Grabber:
    """Publishes one :class:`CameraSource` on ``camera/<name>/rgb`` and ``/info``.

    ``start`` launches the capture and publishing threads; ``stop`` ends them.
    ``finished`` is set when a finite source ended, ``failure`` holds the error when
    the camera can never work (a :class:`CameraConfigError`), and ``done`` is set in
    either case.
    """

    def __init__(self, source: CameraSource, wire: CameraWire, cfg: GrabberConfig):
        if cfg.name not in wire.names:
            raise ValueError(f"camera {cfg.name!r} is not declared on the wire {wire.names}")
        self.source, self.wire, self.cfg = source, wire, cfg
        self.stats = GrabberStats()
        self.slot: LatestSlot[tuple[int, float, np.ndarray]] = LatestSlot()
        self.finished = threading.Event()
        self.done = threading.Event()
        self.failure: Exception | None = None
        self._stop = threading.Event()
        self._seq = 0
        self._threads: list[threading.Thread] = []
        self._info: CameraInfo | None = None
        self._info_size: tuple[int, int] | None = None

    # ------------------------------------------------------------ control
    def start(self) -> Grabber:
        """Start the capture and publishing threads."""
        n = self.cfg.name
        self._threads = [threading.Thread(target=self._capture_loop, name=f"capture-{n}",
                                          daemon=True),
                         threading.Thread(target=self._publish_loop, name=f"publish-{n}",
                                          daemon=True)]
        for t in self._threads:
            t.start()
        return self

    def stop(self, timeout: float = 3.0) -> GrabberStats:
        """Stop both threads (the device is closed by its thread); returns the stats."""
        self._stop.set()
        self.slot.close()
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():  # stuck inside a driver call: it is a daemon thread
                log.warning("%s: thread %s did not stop in %.1f s", self.cfg.name, t.name,
                            timeout)
        return self.stats

    # ------------------------------------------------------------ capture thread
    def _capture_loop(self) -> None:
        name, src, st = self.cfg.name, self.source, self.stats
        backoff = self.cfg.backoff_min_s
        is_open = False
        down_since: float | None = None  # monotonic time the current outage began
        last_outage_event = 0.0
        try:
            while not self._stop.is_set():
                if not is_open:
                    try:
                        src.open()
                    except CameraError as e:
                        st.open_failures += 1
                        now = time.monotonic()
                        if down_since is None:
                            down_since = now
                        if now - last_outage_event >= self.cfg.outage_event_s:
                            last_outage_event = now
                            self.wire.event("camera", f"{name}: cannot open {src.name}: {e}; "
                                            f"retrying every {backoff:.2f}-"
                                            f"{self.cfg.backoff_max_s:.0f} s", "warning",
                                            camera=name, attempts=st.open_failures)
                        else:
                            log.info("%s: still unavailable (%s); retry in %.2f s", name, e,
                                     backoff)
                        self._stop.wait(backoff)
                        backoff = min(2.0 * backoff, self.cfg.backoff_max_s)
                        continue
                    is_open, backoff = True, self.cfg.backoff_min_s
                    if down_since is not None:
                        st.reconnects += 1
                        self.wire.event("camera", f"{name}: {src.name} is back after "
                                        f"{time.monotonic() - down_since:.1f} s; publishing",
                                        "info", camera=name, reconnects=st.reconnects)
                        down_since, last_outage_event = None, 0.0
                try:
                    cap = src.read()
                except CameraError as e:
                    st.read_failures += 1
                    src.close()
                    is_open = False
                    down_since = time.monotonic()
                    last_outage_event = down_since
                    self.wire.event("camera", f"{name}: {e}; closed it, reconnecting", "warning",
                                    camera=name, read_failures=st.read_failures)
                    continue
                except EndOfStream as e:
                    self.wire.event("camera", f"{name}: {e}", "info", camera=name)
                    self.finished.set()
                    return
                if cap is None:
                    continue
                img, stamp = cap
                st.captured += 1
                self.slot.put((self._seq, float(stamp), img))
                self._seq += 1
                st.dropped = self.slot.dropped
        except CameraConfigError as e:
            self.failure = e
            self.wire.event("camera", f"{name}: {e}", "error", camera=name)
        except Exception as e:  # a backend bug: report it instead of dying silently
            self.failure = e
            log.exception("%s: capture thread failed", name)
            self.wire.event("camera", f"{name}: capture failed: {type(e).__name__}: {e}",
                            "error", camera=name)
        finally:
            src.close()
            self.done.set()
            self.slot.close()

    # ------------------------------------------------------------ publishing thread
    def _publish_loop(self) -> None:
        cfg, st = self.cfg, self.stats
        next_info = 0.0
        next_log = time.monotonic() + cfg.log_period_s
        window = (0, 0, 0)  # captured, published, dropped at the last log line
        while True:
            item = self.slot.take(timeout=0.1)
            if item is None and (self._stop.is_set() or self.done.is_set()):
                break
            now = time.monotonic()
            if item is not None:
                seq, stamp, img = item
                t0 = time.perf_counter()
                try:
                    payload = encode_frame(img, seq, stamp, cfg.encoding, cfg.jpeg_quality)
                except CameraError as e:
                    log.warning("%s: %s", cfg.name, e)
                    continue
                st.encode_s_sum += time.perf_counter() - t0
                dt = self.wire.frame(cfg.name, payload)
                st.put_s_sum += dt
                st.put_s_max = max(st.put_s_max, dt)
                st.published += 1
                st.last_seq = seq
                size = (img.shape[1], img.shape[0])
                if size != st.size:
                    st.size = size
                    next_info = self._resolve_info(size)
            if self._info is not None and now >= next_info:
                self.wire.info(cfg.name, self._info)
                st.infos += 1
                next_info = now + cfg.info_period_s
            if now >= next_log:
                window = self._log_window(window, now - next_log + cfg.log_period_s)
                next_log = now + cfg.log_period_s
                self.wire.events.flush()
        st.dropped = self.slot.dropped
        self._log_window(window, cfg.log_period_s, final=True)

    def _resolve_info(self, size: tuple[int, int]) -> float:
        """(Re)build the CameraInfo for frames of ``size``; returns when to publish it."""
        info, why = resolve_info(self.cfg.calibration, self.source.intrinsics(), *size)
        if info is None and self._info_size != size:
            self.wire.event("camera", f"{self.cfg.name}: {why}", "warning", camera=self.cfg.name)
        self._info, self._info_size = info, size
        return 0.0  # publish at once

    def _log_window(self, prev: tuple[int, int, int], span: float,
                    final: bool = False) -> tuple[int, int, int]:
        st, name = self.stats, self.cfg.name
        cur = (st.captured, st.published, self.slot.dropped)
        c, p, d = (a - b for a, b in zip(cur, prev))
        put_ms = 1e3 * st.put_s_sum / max(1, st.published)
        line = (f"{name}: {c} captured, {p} published, {d} dropped in {span:.1f} s "
                f"({c / span:.1f} fps in, {p / span:.1f} out); put {put_ms:.2f} ms mean, "
                f"{1e3 * st.put_s_max:.1f} ms max")
        if final:
            line = (f"{name}: stopped: {st.captured} captured, {st.published} published, "
                    f"{st.dropped} dropped, {st.reconnects} reconnects")
            self.wire.event("camera", line, "info", camera=name, captured=st.captured,
                            published=st.published, dropped=st.dropped,
                            reconnects=st.reconnects)
        elif d:
            # a slow network or encoder: say so on the wire as well as in the log
            self.wire.event("camera", line + " (network or encoder slower than the camera)",
                            "warning", camera=name, captured=c, published=p, dropped=d,
                            window_s=round(span, 3), dropped_total=cur[2])
        else:
            log.info("%s", line)
        return cur
