"""The host timing probe: stall detection, and the replay of a loop over recorded stalls."""

from __future__ import annotations

import math
import sys
import threading

import pytest

from sinusim.bench.host_floor import probe_host, replay_misses


def _probe(gaps: list[tuple[float, float]], *, burst: tuple[float, float] = (0.0, 1.0)) -> dict:
    return {"gaps": gaps, "bursts": [burst]}


def test_replay_counts_a_stall_longer_than_the_period_as_one_miss_and_skips_its_slots() -> None:
    # A stall from 100.2 to 103.5 ms covers the deadlines at 101-103 ms: the 101 ms tick starts at
    # 103.5 ms (a miss), the slots gone (102, 103 ms) are skipped and the loop goes on at 104 ms.
    probe = _probe([(0.1002, 0.1035)])
    res = replay_misses(probe, rate_hz=1000.0, compute_ms=0.0)
    assert res["misses"] == 1
    clean = replay_misses(_probe([]), rate_hz=1000.0, compute_ms=0.0)
    assert clean["misses"] == 0
    assert clean["ticks"] - res["ticks"] == 2


def test_replay_adds_a_stall_inside_the_tick_to_its_compute_time() -> None:
    # The 200 ms tick runs 0.1 ms, loses 0.5 ms, then needs the rest of its compute time.
    probe = _probe([(0.2001, 0.2006)])
    assert replay_misses(probe, rate_hz=1000.0, compute_ms=0.3)["misses"] == 0  # ends at 200.8 ms
    assert replay_misses(probe, rate_hz=1000.0, compute_ms=0.6)["misses"] == 1  # ends at 201.1 ms
    assert replay_misses(_probe([]), rate_hz=1000.0, compute_ms=0.99)["misses"] == 0


def test_replay_never_charges_a_stall_outside_its_burst() -> None:
    probe = {"gaps": [(1.5, 1.6)], "bursts": [(0.0, 1.0), (2.0, 3.0)]}
    assert replay_misses(probe, rate_hz=200.0, compute_ms=1.0)["misses"] == 0


@pytest.mark.parametrize("bad", [math.nan, -1.0, math.inf])
def test_replay_rejects_a_bad_compute_time(bad: float) -> None:
    with pytest.raises(ValueError, match="compute_ms"):
        replay_misses(_probe([]), rate_hz=1000.0, compute_ms=bad)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan])
def test_probe_rejects_a_bad_duration(bad: float) -> None:
    with pytest.raises(ValueError, match="duration_s > 0"):
        probe_host(duration_s=bad)


def test_probe_sees_a_thread_that_holds_the_gil_as_stalls_and_floor_misses() -> None:
    # With a 20 ms switch interval, a pure-Python thread keeps the probe off the GIL for ~20 ms at a time.
    saved = sys.getswitchinterval()
    stop = threading.Event()

    def hog() -> None:
        while not stop.is_set():
            pass

    sys.setswitchinterval(0.02)
    th = threading.Thread(target=hog, daemon=True)
    th.start()
    try:
        res = probe_host(duration_s=0.4, burst_s=0.2, rest_s=0.01, realtime=False)
    finally:
        stop.set()
        th.join()
        sys.setswitchinterval(saved)
    assert res["stalls"]["over_5_ms"] >= 3
    assert res["max_stall_ms"] > 10.0
    assert res["stalled_percent"] > 20.0
    assert res["stall_charged_as_cpu_percent"] < 50.0  # waiting for the GIL is sleeping, not running
    by_rate = {r["rate_hz"]: r for r in res["rates"]}
    assert by_rate[1000.0]["floor_misses"] >= 3
    assert by_rate[1000.0]["lateness_p99_ms"] > 5.0
    # The replay of the recorded stalls reproduces the probe's own count (same loop semantics).
    replay = replay_misses(res, rate_hz=1000.0, compute_ms=0.0)
    assert abs(replay["misses"] - by_rate[1000.0]["floor_misses"]) <= 2
    assert abs(res["spun_s"] - 0.4) < 0.05
