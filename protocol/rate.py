"""Pacing for every periodic loop and limiter: an absolute-time schedule and a token bucket.

Used by the daemon's tick, the follower's 1 kHz cycle and every event publisher, so
"on time", "missed" and "suppressed" mean the same thing everywhere.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable


class RateLoop:
    """An absolute schedule: cycle k is due at ``t0 + k * period`` (sleeping never drifts).

    ``wait`` sleeps until the next cycle is due. A cycle that starts after its due time
    means the previous one ran past its deadline: an overrun. A wake-up a whole period
    or more late does not burst to catch up: the slots that passed are counted as
    missed and skipped, so the schedule stays on its grid and the caller learns how many
    cycles of real time went by. ``reanchor`` starts the grid again from now (after a
    pause, or when the loop's clock jumped).
    """

    def __init__(self, rate: float | None, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], object] = time.sleep, *, period: float | None = None):
        if period is None:
            ok = isinstance(rate, int | float) and not isinstance(rate, bool)
            if not (ok and math.isfinite(rate) and rate > 0):
                raise ValueError(f"rate must be a finite number > 0, got {rate!r}")
            period = 1.0 / rate
        elif not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a finite number > 0, got {period!r}")
        self.period = float(period)
        self.rate = 1.0 / self.period if rate is None else float(rate)
        self._clock, self._sleep = clock, sleep
        self.overruns = 0  # cycles that started after their due time
        self.missed = 0  # slots skipped because a wake-up came a period or more late
        self.ticks = 0  # calls of ``fn`` by ``run``
        self.max_late_s = 0.0  # the latest any cycle started after its due time
        self.reanchor()

    @classmethod
    def every(cls, period: float, clock: Callable[[], float] = time.perf_counter,
              sleep: Callable[[float], object] = time.sleep) -> RateLoop:
        """A schedule of one cycle every ``period`` seconds (exactly that period)."""
        return cls(None, clock, sleep, period=period)

    @property
    def dt(self) -> float:
        """The period, s (the follower's name for it)."""
        return self.period

    def reanchor(self) -> None:
        """Make now cycle 0: the next cycle is due one period from now."""
        self.t0 = self._clock()
        self.k = 0

    def wait(self, stop: threading.Event | None = None) -> int:
        """Sleep until the next cycle is due; return the cycles advanced (1 + missed).

        With ``stop``, the sleep ends early when it is set (the return value is then 1).
        """
        self.k += 1
        due = self.t0 + self.k * self.period
        now = self._clock()
        if now < due:
            if stop is not None:
                if stop.wait(due - now):
                    return 1
            else:
                self._sleep(due - now)
            now = self._clock()
        else:
            self.overruns += 1  # the caller's work ran into this cycle's slot
        late = now - due
        self.max_late_s = max(self.max_late_s, late)
        skipped = max(0, math.floor(late / self.period))
        if skipped:
            self.k += skipped
            self.missed += skipped
        return 1 + skipped

    def run(self, fn: Callable[[], None], stop: threading.Event,
            done: Callable[[], bool] = lambda: False,
            on_error: Callable[[Exception], None] | None = None) -> None:
        """Call ``fn`` once per cycle until ``stop`` is set or ``done()`` is true.

        An exception from ``fn`` goes to ``on_error`` (the loop goes on) or, without
        one, ends the loop.
        """
        self.reanchor()
        while not stop.is_set() and not done():
            try:
                fn()
            except Exception as e:
                if on_error is None:
                    raise
                on_error(e)
            self.ticks += 1
            if stop.is_set() or done():
                break
            self.wait(stop)


class TokenBucket:
    """Allows at most ``burst + rate * T`` events in any interval of ``T`` seconds.

    Starts full (``burst`` tokens); each allowed event takes one, tokens come back at
    ``rate`` per second up to ``burst``. Refused events are counted in ``suppressed``.
    """

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic):
        if not (math.isfinite(rate) and rate > 0 and math.isfinite(burst) and burst >= 1):
            raise ValueError(f"need rate > 0 and burst >= 1, got rate={rate!r} burst={burst!r}")
        self.rate, self.burst, self._clock = float(rate), float(burst), clock
        self.tokens = self.burst
        self.last = clock()
        self.suppressed = 0
        self._lock = threading.Lock()

    def allow(self) -> bool:
        """Take a token if one is there (True), else count a suppressed event (False)."""
        with self._lock:
            now = self._clock()
            self.tokens = min(self.burst, self.tokens + max(0.0, now - self.last) * self.rate)
            self.last = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return True
            self.suppressed += 1
            return False

    def take_suppressed(self) -> int:
        """The events refused since the last call (and reset the count)."""
        with self._lock:
            n, self.suppressed = self.suppressed, 0
            return n
