"""The follower's 1 kHz loop: absolute-time schedule, twin inbox, core, backend.

Cycle k starts at t0 + k*dt (``protocol.rate.RateLoop``: never "sleep dt after the
last one", which drifts); a late wake-up counts the cycles it skipped as missed and
the core advances by all of them, so the commanded trajectory keeps real time. A
paced backend (a real Franka) keeps time itself: ``read`` blocks until its next
cycle and says how many passed.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from realissim.protocol.rate import RateLoop

from .backend import Backend
from .core import SHUTDOWN, STOPPED, Follower, stop_time_bound

log = logging.getLogger("realissim.follower")
REST_CYCLES = 5  # resting commands before a motion is finished


@dataclass
class LoopStats:
    """What one run of the loop did."""

    cycles: int = 0
    missed: int = 0
    max_late_ms: float = 0.0
    wall_s: float = 0.0


# inbox items: ("q", RobotQ-like with .q .seq .mode .sim_time, arrival) or ("bad", reason, arrival)
Inbox = deque


def drain(core: Follower, inbox: Inbox) -> None:
    """Hand every queued twin message to the core with its arrival time."""
    while inbox:
        kind, item, t = inbox.popleft()
        if kind == "q":
            core.on_twin(item.q, item.seq, t, item.mode, item.sim_time)
        else:
            core.reject(str(item), t)


def run(core: Follower, backend: Backend, inbox: Inbox, shutdown: Callable[[], bool],
        on_cycle: Callable[[float, np.ndarray, np.ndarray, Follower], None],
        clock: Callable[[], float] = time.monotonic, abort: Callable[[], bool] = lambda: False,
        stats: LoopStats | None = None) -> LoopStats:
    """Run cycles until a requested shutdown has brought the robot to rest (or ``abort``)."""
    dt = core.cfg.dt
    stats = stats or LoopStats()
    rate: RateLoop | None = None
    t_start = clock()
    deadline = None
    held = 0
    while not abort():
        if backend.paced:
            q_m, dq_m = backend.read()  # blocks until the robot's next cycle
            n = max(1, int(backend.elapsed_cycles))
        else:
            rate = rate or RateLoop.every(dt, clock)
            n = rate.wait()
            q_m, dq_m = backend.read()
        if stats.cycles == 0:
            n = 1  # the first command is the resting start pose, whatever the wait
        stats.missed += n - 1
        now = clock()
        drain(core, inbox)
        if shutdown() and deadline is None:
            core.request_stop(SHUTDOWN, "follower shutting down", now)
            deadline = now + stop_time_bound(core.cfg) + 0.5
        q_c, dq_c = core.step(now, n)
        backend.command(q_c, dq_c)
        stats.cycles += 1
        late_ms = rate.max_late_s * 1e3 if rate is not None else (n - 1) * dt * 1e3
        stats.max_late_ms = max(stats.max_late_ms, late_ms)
        on_cycle(now, q_m, dq_m, core)
        held = held + 1 if core.state == STOPPED and core.at_rest else 0
        # finish only after a few identical commands: libfranka judges "at rest" on the
        # finite differences, which trail the last braking cycle
        if deadline is not None and held >= REST_CYCLES:
            break
        if deadline is not None and now > deadline:
            log.error("robot not at rest %.2f s after the shutdown request; stopping anyway",
                      now - deadline + stop_time_bound(core.cfg) + 0.5)
            break
    stats.wall_s = clock() - t_start
    return stats
