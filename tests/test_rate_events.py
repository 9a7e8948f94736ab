"""The shared schedule, token bucket and events publisher (protocol.rate, protocol.events)."""

from __future__ import annotations

import logging
import threading
import uuid

import pytest

from realissim.protocol.events import EventPublisher
from realissim.protocol.keys import Keys
from realissim.protocol.messages import Event
from realissim.protocol.rate import RateLoop, TokenBucket
from realissim.protocol.session import open_session

from .conftest import Collector, free_port


class FakeClock:
    """A clock the test advances; ``sleep`` advances it too."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


# ---------------------------------------------------------------- RateLoop
def test_rate_loop_counts_overruns_and_skips_whole_missed_periods():
    c = FakeClock()
    r = RateLoop(100.0, clock=c, sleep=c.sleep)
    assert r.period == pytest.approx(0.01) and r.rate == 100.0
    assert r.wait() == 1 and c.t == pytest.approx(100.01)  # on time: sleeps to the slot
    c.t += 0.015  # the work took 1.5 periods: the next slot has passed, no whole one missed
    assert r.wait() == 1 and r.overruns == 1 and r.missed == 0
    assert c.t == pytest.approx(100.025)  # started at once, no sleep
    assert r.wait() == 1 and c.t == pytest.approx(100.03)  # back on the grid
    c.t += 0.045  # a stall to 100.075: the slots at .04, .05, .06 and .07 have passed
    assert r.wait() == 4 and r.overruns == 2 and r.missed == 3  # this cycle takes .07's
    assert r.wait() == 1 and c.t == pytest.approx(100.08)  # still on the grid, no burst
    c.t += 0.0042
    r.reanchor()
    assert r.wait() == 1 and c.t == pytest.approx(100.0942)  # the grid starts again from then


def test_rate_loop_run_calls_until_done_and_routes_errors():
    c = FakeClock()
    r = RateLoop.every(0.001, clock=c, sleep=c.sleep)  # run sleeps on ``stop``: keep it short
    calls, errors = [], []

    def fn() -> None:
        calls.append(c.t)
        if len(calls) == 2:
            raise RuntimeError("boom")

    stop = threading.Event()
    r.run(fn, stop, done=lambda: len(calls) >= 4, on_error=errors.append)
    assert len(calls) == 4 and r.ticks == 4 and [str(e) for e in errors] == ["boom"]

    def fails() -> None:
        raise RuntimeError("no handler")

    with pytest.raises(RuntimeError, match="no handler"):  # without on_error it ends the loop
        RateLoop.every(0.001, clock=c, sleep=c.sleep).run(fails, stop)
    stop.set()
    r.run(fn, stop)  # a set stop: nothing runs
    assert len(calls) == 4


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), True])
def test_rate_loop_refuses_bad_rates(bad):
    with pytest.raises(ValueError):
        RateLoop(bad)


# ---------------------------------------------------------------- TokenBucket
def _max_in_window(times: list[float], window: float) -> int:
    best, j = 0, 0
    for i, t in enumerate(times):
        while times[j] <= t - window:
            j += 1
        best = max(best, i - j + 1)
    return best


def test_token_bucket_bounds_every_window_and_counts_the_rest():
    c = FakeClock()
    b = TokenBucket(rate=40.0, burst=10.0, clock=c)
    allowed = []
    for _ in range(3000):  # a flood: one attempt a millisecond for 3 s
        if b.allow():
            allowed.append(c.t)
        c.t += 0.001
    assert _max_in_window(allowed, 1.0) <= 50
    assert len(allowed) >= 10 + 40 * 2.9  # and it does let the rate through
    assert b.take_suppressed() == 3000 - len(allowed) and b.suppressed == 0


# ---------------------------------------------------------------- EventPublisher
@pytest.fixture
def wire():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = open_session("router", listen=[ep])
    client = open_session("client", connect=[ep])
    yield router, client
    client.close()
    router.close()


def _matched(pub: EventPublisher) -> None:
    end = threading.Event()
    for _ in range(500):
        if pub.matched():
            return
        end.wait(0.01)
    raise AssertionError("the events subscriber never matched")


def test_events_are_limited_to_50_a_second_and_suppressed_counts_are_reported(wire, caplog):
    router, client = wire
    keys = Keys(f"ev{uuid.uuid4().hex[:6]}")
    got = Collector(router, keys.events, Event.decode)
    c = FakeClock()
    log = logging.getLogger("test.events")
    pub = EventPublisher(client, keys, "tester", log, clock=c)
    _matched(pub)
    kinds = [f"k{i}" for i in range(8)]
    sent_times = []
    with caplog.at_level(logging.INFO, logger="test.events"):
        for i in range(2000):  # 2 s of a flood over many kinds: 1000 events a second
            if pub.event(kinds[i % len(kinds)], f"flood {i}", "warning", n=i):
                sent_times.append(c.t)
            c.t += 0.001
        c.t += 2.0  # the flood is over
        reported = pub.flush()
    assert _max_in_window(sent_times, 1.0) <= 50  # the documented 50/s, in any second
    got.wait_for(lambda e: e.kind == "suppressed", 5)
    events = got.snapshot()
    flood = [e for e in events if e.kind in kinds]
    assert len(flood) == len(sent_times) == pub.published - 1
    # nothing silently lost: published + noted on later events + the final report = all
    noted = sum(e.detail.get("suppressed_before", 0) for e in flood)
    summary = next(e for e in events if e.kind == "suppressed")
    assert sum(summary.detail["suppressed"].values()) == reported
    assert len(flood) + noted + reported == 2000 == len(flood) + pub.suppressed
    # the log is limited like the wire: one line per published event, not per attempt
    lines = [r for r in caplog.records if r.name == "test.events"]
    assert len(lines) == len(flood) + 1
    assert any("similar suppressed before" in r.getMessage() for r in lines)
    pub.close()
    got.close()


def test_one_noisy_kind_does_not_silence_the_others(wire):
    router, client = wire
    keys = Keys(f"ev{uuid.uuid4().hex[:6]}")
    got = Collector(router, keys.events, Event.decode)
    c = FakeClock()
    pub = EventPublisher(client, keys, "tester", clock=c)
    _matched(pub)
    for i in range(500):
        pub.event("rejected", f"bad {i}", "warning")
    assert pub.event("follower", "following -> stopping:stale", "warning")
    ev = got.wait_for(lambda e: e.kind == "follower", 5)
    assert ev.source == "tester" and ev.level == "warning"
    assert sum(e.kind == "rejected" for e in got.snapshot()) <= 10  # its burst, no more
    with pytest.raises(ValueError, match="event level"):
        pub.event("info", "x", "loud")
    pub.close()
    got.close()
