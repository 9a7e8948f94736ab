"""How the tick is paced against a simulated world: free running or in lockstep.

A lockstep world (the lab, or any client following the twin's ``state.sim_time``)
stamps its frames with sim time; before each tick the twin waits until every real
camera has a frame no more than ``lag`` seconds of sim time behind it. While it
waits it re-publishes its newest state, so a world that missed one (``state`` is
sent with congestion control DROP) or joined late still sees the clock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class FreeRun:
    """The tick never waits (real cameras, real time)."""

    lag: float | None = None

    def wait(self, ready: Callable[[], bool], pump: Callable[[], None],
             stop: threading.Event) -> bool:
        """Return at once: there is nothing to wait for."""
        return True


class Lockstep:
    """Hold each tick until ``ready()``; ``pump()`` runs while waiting (drain input, republish)."""

    def __init__(self, lag: float = 0.05, timeout: float = 5.0, poll: float = 0.002,
                 republish: float = 0.02):
        if not lag >= 0.0:
            raise ValueError(f"lockstep lag must be >= 0 s, got {lag!r}")
        self.lag, self.timeout, self.poll, self.republish = float(lag), timeout, poll, republish
        self.timeouts = 0

    def wait(self, ready: Callable[[], bool], pump: Callable[[], None],
             stop: threading.Event, republish: Callable[[], None] | None = None) -> bool:
        """Block until ``ready()`` (True) or ``timeout`` s passed (False) or ``stop`` is set."""
        t0 = time.monotonic()
        end, next_pub = t0 + self.timeout, t0 + self.republish
        while not stop.is_set():
            pump()
            if ready():
                return True
            now = time.monotonic()
            if now > end:
                self.timeouts += 1
                return False
            if republish is not None and now >= next_pub:
                republish()
                next_pub = now + self.republish
            time.sleep(self.poll)
        return True
