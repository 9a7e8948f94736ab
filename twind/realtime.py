"""The tick thread's CPU placement and scheduling class, as robot hosts run control loops.

A 240 Hz tick has 4.2 ms; on a shared host the scheduler may hand its core to the lab
renderer, a Zenoh thread or another process for a whole slice. Pinning the tick thread to
its own CPUs and giving it a real-time (SCHED_FIFO) priority is the usual remedy
(libfranka asks the same of its control thread). Both apply to the calling thread only
(Linux: a thread's affinity and policy are its own); threads it starts later inherit them.
"""

from __future__ import annotations

import os


def parse_cpus(text: str) -> set[int]:
    """'2,3' or '2-5' or '1,4-6' -> a set of CPU ids; ValueError with a reason otherwise."""
    cpus: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ValueError(f"CPU list {text!r}: {part!r} is not a CPU id or range") from None
        if a < 0 or b < a:
            raise ValueError(f"CPU list {text!r}: bad range {part!r}")
        cpus.update(range(a, b + 1))
    usable = os.sched_getaffinity(0)
    if not cpus <= usable:
        raise ValueError(f"CPUs {sorted(cpus - usable)} are not usable here "
                         f"(this process may run on {sorted(usable)})")
    return cpus


def pin_thread(cpus: set[int]) -> None:
    """Restrict the calling thread to ``cpus``."""
    os.sched_setaffinity(0, cpus)


def check_priority(priority: int) -> int:
    """``priority`` if it is a SCHED_FIFO priority (1-99); ValueError otherwise."""
    if not 1 <= priority <= 99:
        raise ValueError(f"a real-time priority lies in 1..99, got {priority}")
    return priority


def set_fifo_priority(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` (1-99) for the calling thread; None on success, else why
    not (no CAP_SYS_NICE / rtprio limit: the thread keeps its normal policy)."""
    check_priority(priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return ("not permitted (needs CAP_SYS_NICE, or an rtprio limit in "
                "/etc/security/limits.conf, as libfranka's real-time set-up)")
    except OSError as e:
        return str(e)
    return None


def describe_thread() -> str:
    """The calling thread's CPUs and scheduling policy, for the log."""
    policy = os.sched_getscheduler(0)
    name = {os.SCHED_OTHER: "normal", os.SCHED_FIFO: "SCHED_FIFO",
            os.SCHED_RR: "SCHED_RR"}.get(policy, str(policy))
    prio = os.sched_getparam(0).sched_priority
    return (f"CPUs {sorted(os.sched_getaffinity(0))}, "
            f"{name}{f' {prio}' if policy != os.SCHED_OTHER else ''}")
