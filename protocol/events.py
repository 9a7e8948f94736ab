"""The one ``events`` publisher of the daemon and every client, rate-limited on wire and log.

A flood of bad input must not become a flood of messages or of log lines, and one
noisy kind must not silence the others. So every event passes two token buckets:
one for its kind (a flood of ``rejected`` gets at most 15 through in any second)
and one for the process (at most 50 in any second: the documented 50/s). A refused
event is neither published nor logged, only counted; the next event of its kind
carries ``detail.suppressed_before`` and says so in its log line, and ``flush``
reports what is still uncounted once a flood is over.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from .keys import Keys
from .messages import LEVELS, Event
from .rate import TokenBucket

# any one second: at most BURST + RATE = 50 events per process (the documented 50/s) and
# KIND_BURST + KIND_RATE of one kind; a kind's burst is half the process's, so a flood of
# one kind always leaves room for the others
EVENT_BURST, EVENT_RATE = 20.0, 30.0
KIND_BURST, KIND_RATE = 10.0, 5.0
FLUSH_QUIET_S = 1.0  # a flood counts as over after this long without a suppressed event
_LOG_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
               "error": logging.ERROR}


class EventPublisher:
    """Publishes ``Event`` messages on ``keys.events`` as ``source`` and logs each one it sends."""

    def __init__(self, session: zenoh.Session, keys: Keys, source: str,
                 log: logging.Logger | None = None, clock: Callable[[], float] = time.monotonic,
                 rate: float = EVENT_RATE, burst: float = EVENT_BURST,
                 kind_rate: float = KIND_RATE, kind_burst: float = KIND_BURST):
        self.source = source
        self.log = log or logging.getLogger("realissim.events")
        self._clock = clock
        self._total = TokenBucket(rate, burst, clock)
        self._kind_rate, self._kind_burst = kind_rate, kind_burst
        self._kinds: dict[str, TokenBucket] = {}
        self._suppressed: dict[str, int] = {}  # kind -> refused since its last published event
        self._last_suppressed = 0.0
        self._lock = threading.Lock()
        self.published = 0
        self.suppressed = 0  # every refused event, ever
        self._pub = session.declare_publisher(keys.events,
                                              congestion_control=zenoh.CongestionControl.BLOCK)

    def event(self, kind: str, reason: str, level: str = "info", source: str | None = None,
              **detail: Any) -> bool:
        """Publish and log one event unless the rate limit refuses it; True if it went out."""
        if level not in LEVELS:
            raise ValueError(f"event level must be one of {list(LEVELS)}, got {level!r}")
        with self._lock:
            bucket = self._kinds.get(kind)
            if bucket is None:
                bucket = self._kinds[kind] = TokenBucket(self._kind_rate, self._kind_burst,
                                                         self._clock)
            # the kind first: a flood spends its own tokens, not the process's
            if not (bucket.allow() and self._total.allow()):
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                self.suppressed += 1
                self._last_suppressed = self._clock()
                return False
            before = self._suppressed.pop(kind, 0)
        if before:
            detail["suppressed_before"] = before
        self._send(Event(kind, reason, source or self.source, level, time.time(), detail))
        return True

    def flush(self, force: bool = False) -> int:
        """Report suppressed events not yet reported, once a flood is over (or now, ``force``).

        Cheap when there is nothing to report: call it from any periodic loop. Returns the
        number of suppressed events it reported.
        """
        with self._lock:
            if not self._suppressed or (
                    not force and self._clock() - self._last_suppressed < FLUSH_QUIET_S):
                return 0
            counts, self._suppressed = self._suppressed, {}
        n = sum(counts.values())
        self._send(Event("suppressed", f"{n} events were suppressed by the rate limit "
                         f"({', '.join(f'{k}: {v}' for k, v in sorted(counts.items()))})",
                         self.source, "warning", time.time(), {"suppressed": counts}))
        return n

    def matched(self) -> bool:
        """Whether a subscriber of ``events`` is known to this session yet."""
        return self._pub.matching_status.matching

    def close(self) -> None:
        """Report what is still suppressed, then undeclare the publisher."""
        try:
            self.flush(force=True)
            self._pub.undeclare()
        except Exception as e:  # a closed session has undeclared already
            self.log.debug("events publisher close failed: %s", e)

    def _send(self, ev: Event) -> None:
        n = ev.detail.get("suppressed_before", 0)
        self.log.log(_LOG_LEVELS[ev.level], "%s: %s%s%s", ev.kind,
                     f"[{ev.source}] " if ev.source != self.source else "", ev.reason,
                     f" ({n} similar suppressed before)" if n else "")
        try:
            self._pub.put(ev.encode())
            self.published += 1
        except Exception as e:  # a closing session must not take the caller down
            self.log.debug("event publish failed: %s", e)
