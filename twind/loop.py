"""A fixed-period scheduler that measures every tick and counts overruns."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class RateLoop:
    """Calls a function every ``1/rate`` s on an absolute schedule (no drift).

    A tick that ends after its deadline is an overrun; when the loop falls more
    than one period behind it re-anchors instead of bursting to catch up.
    """

    def __init__(self, rate: float):
        if rate <= 0:
            raise ValueError("rate must be > 0")
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.overruns = 0
        self.ticks = 0

    def run(self, fn: Callable[[], None], stop: threading.Event,
            done: Callable[[], bool] = lambda: False,
            on_error: Callable[[Exception], None] | None = None) -> None:
        """Run ``fn`` each period until ``stop`` is set or ``done()`` is true."""
        nxt = time.perf_counter()
        while not stop.is_set() and not done():
            try:
                fn()
            except Exception as e:
                if on_error is None:
                    raise
                on_error(e)
            self.ticks += 1
            nxt += self.period
            now = time.perf_counter()
            if now > nxt:
                self.overruns += 1
                if now - nxt > self.period:
                    nxt = now
                continue
            stop.wait(max(0.0, nxt - time.perf_counter()))
