"""ControlLoop: rate, skipped slots, watchdog, stats snapshot, interpreter settings restored."""

from __future__ import annotations

import gc
import os
import sys
import threading
import time

import pytest

from sinusim.server.loop import ControlLoop, LoopStats


def test_runs_at_rate_and_restores_interpreter_settings() -> None:
    switch_before, gc_before = sys.getswitchinterval(), gc.isenabled()
    calls: list[int] = []
    loop = ControlLoop(lambda k, t: calls.append(k), rate_hz=200)
    loop.start()
    time.sleep(0.05)
    assert sys.getswitchinterval() < switch_before and not gc.isenabled()
    time.sleep(0.95)
    loop.stop()
    assert sys.getswitchinterval() == switch_before and gc.isenabled() == gc_before
    stats = loop.stats()
    # A loaded shared machine can stall a thread for tens of ms; slots are then skipped, never replayed.
    assert 120 <= stats.ticks <= 205
    assert calls == sorted(set(calls))
    assert stats.ticks == len(calls)
    assert stats.compute_p99_ms < 5.0 and not stats.watchdog_tripped


def test_slow_ticks_skip_slots_and_trip_the_watchdog_once() -> None:
    reasons: list[str] = []
    indices: list[int] = []

    def slow(k: int, t: float) -> None:
        indices.append(k)
        time.sleep(0.012)  # > 2 periods at 200 Hz

    loop = ControlLoop(slow, rate_hz=200, miss_threshold=5, on_watchdog=reasons.append)
    loop.start()
    time.sleep(0.4)
    loop.stop()
    stats = loop.stats()
    assert len(reasons) == 1 and "consecutive deadline misses" in reasons[0]
    assert stats.watchdog_tripped and stats.watchdog_reason == reasons[0]
    assert stats.deadline_misses == stats.ticks >= 5
    gaps = [b - a for a, b in zip(indices, indices[1:])]
    assert min(gaps) >= 2  # the missed slots are skipped, the ideal timeline kept
    loop.rearm_watchdog()
    assert not loop.stats().watchdog_tripped and loop.stats().consecutive_misses == 0


def test_a_failing_tick_counts_as_a_miss_and_the_loop_goes_on() -> None:
    count = [0]

    def tick(k: int, t: float) -> None:
        count[0] += 1
        if count[0] == 3:
            raise RuntimeError("boom")

    loop = ControlLoop(tick, rate_hz=500, miss_threshold=1000)
    loop.start()
    time.sleep(0.2)
    loop.stop()
    assert count[0] > 10 and loop.stats().deadline_misses >= 1


def test_stats_snapshot_is_consistent_under_concurrent_reads() -> None:
    def busy(k: int, t: float) -> None:
        if k % 7 == 0:
            time.sleep(0.011)

    loop = ControlLoop(busy, rate_hz=200, miss_threshold=10_000, publish_every_s=0.005)
    bad: list[LoopStats] = []
    seen: list[LoopStats] = []
    stop = threading.Event()

    def reader() -> None:
        last = 0
        while not stop.is_set():
            s = loop.stats()
            ok = (s.ticks >= last and 0 <= s.deadline_misses <= s.ticks and s.consecutive_misses <= s.deadline_misses
                  and s.compute_p50_ms <= s.compute_p99_ms and s.period_error_p50_ms <= s.period_error_p99_ms)
            if not ok:
                bad.append(s)
            last = s.ticks
            seen.append(s)

    readers = [threading.Thread(target=reader) for _ in range(3)]
    loop.start()
    for r in readers:
        r.start()
    time.sleep(0.5)
    stop.set()
    for r in readers:
        r.join()
    loop.stop()
    assert not bad
    assert len({s.ticks for s in seen}) > 5 and loop.stats().deadline_misses > 0


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        ControlLoop(lambda k, t: None, rate_hz=float("nan"))
    with pytest.raises(ValueError, match="miss_threshold"):
        ControlLoop(lambda k, t: None, rate_hz=200, miss_threshold=0)


@pytest.mark.parametrize("realtime", [True, False])
def test_loop_thread_reports_the_scheduling_it_got(realtime: bool) -> None:
    seen: list[int] = []
    loop = ControlLoop(lambda k, t: seen.append(os.sched_getscheduler(0)), rate_hz=200, realtime=realtime)
    loop.start()
    time.sleep(0.1)
    loop.stop()
    assert seen, "the loop never ticked"
    fifo = all(s == os.SCHED_FIFO for s in seen)
    # SCHED_FIFO needs CAP_SYS_NICE; whatever the loop got, it must say so truthfully.
    assert loop.priority.startswith("SCHED_FIFO") == fifo
    assert loop.priority in ("SCHED_FIFO 10", "nice -10", "normal")
    if not realtime:
        assert not fifo
