"""The tick thread's CPU pinning and real-time priority (Linux scheduling, per thread)."""

from __future__ import annotations

import os
import threading

import pytest

from realissim.twind import realtime


def test_cpu_lists_parse_and_unusable_cpus_are_refused():
    usable = sorted(os.sched_getaffinity(0))
    assert realtime.parse_cpus(str(usable[0])) == {usable[0]}
    if len(usable) > 1 and usable[1] == usable[0] + 1:
        assert realtime.parse_cpus(f"{usable[0]}-{usable[1]}") == set(usable[:2])
    for bad, why in (("x", "not a CPU id"), ("3-1", "bad range"), ("-1", "not a CPU id"),
                     ("100000", "not usable here")):
        with pytest.raises(ValueError, match=why):
            realtime.parse_cpus(bad)


def _in_thread(fn):
    """fn's result in a fresh thread (affinity and policy are per thread: the test's own
    thread keeps its own)."""
    out = {}
    t = threading.Thread(target=lambda: out.update(r=fn()))
    t.start()
    t.join()
    return out["r"]


def test_pinning_applies_to_the_calling_thread_only():
    cpu = min(os.sched_getaffinity(0))
    before = os.sched_getaffinity(0)

    def pinned():
        realtime.pin_thread({cpu})
        return os.sched_getaffinity(0), realtime.describe_thread()

    got, text = _in_thread(pinned)
    assert got == {cpu} and f"CPUs [{cpu}]" in text
    assert os.sched_getaffinity(0) == before


def test_a_fifo_priority_is_set_or_refused_with_a_reason():
    def fifo():
        why = realtime.set_fifo_priority(5)
        return why, os.sched_getscheduler(0), realtime.describe_thread()

    why, policy, text = _in_thread(fifo)
    if why is None:  # a host that grants it (root with CAP_SYS_NICE)
        assert policy == os.SCHED_FIFO and "SCHED_FIFO 5" in text
    else:
        assert policy == os.SCHED_OTHER and "CAP_SYS_NICE" in why
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the test's thread is untouched
    with pytest.raises(ValueError, match="1..99"):
        realtime.set_fifo_priority(0)
