"""The timing floor of this machine: what an ideal loop with no work would see.

A thread at the control loop's priority (``sinusim.server.loop.raise_thread_priority``)
spins on ``time.perf_counter`` and keeps the deadlines of ideal loops at the
given rates, on the same ideal timeline and with the same skipping of slots
gone as ``sinusim.server.loop.ControlLoop``. Every gap between two consecutive clock
readings longer than 0.2 ms is time the thread did not run (the probe does no
work and holds no lock: the OS or the hypervisor took the CPU away; the
thread CPU time the kernel charged during the gaps tells which of the two). A
deadline reached later than one period is a miss that no controller, however
fast, could have avoided: the *floor* of the loop benchmark's miss rate,
measured in the same run.

The spin is cut into ``burst_s`` bursts with ``rest_s`` sleeps, because a
``SCHED_FIFO`` thread that spins for more than 0.95 s of a second is
throttled by the kernel (``sched_rt_runtime_us``), which would count as a stall.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np

from sinusim.bench.timing import gc_out_of_timing
from sinusim.server.loop import next_slot, raise_thread_priority

#: Gaps longer than these are counted as stalls [ms].
STALL_EDGES_MS: tuple[float, ...] = (0.2, 1.0, 5.0)


def _spin(rates_hz: tuple[float, ...], duration_s: float, burst_s: float, rest_s: float,
          realtime: bool, out: dict[str, Any]) -> None:
    out["priority"] = raise_thread_priority(realtime=realtime)
    lateness: list[list[float]] = [[] for _ in rates_hz]
    misses = [0] * len(rates_hz)
    gaps: list[tuple[float, float]] = []  # (start, end) [s, perf_counter]
    bursts: list[tuple[float, float]] = []
    spun = 0.0
    clock = time.perf_counter
    cpu = time.thread_time
    charged = 0.0  # thread CPU time the kernel counted during the gaps [s]
    periods = [1.0 / r for r in rates_hz]
    while spun < duration_s:
        span = min(burst_s, duration_s - spun)
        t0 = clock()
        slots = [1] * len(rates_hz)
        deadlines = [t0 + p for p in periods]
        last = t0
        last_cpu = cpu()
        t = t0
        while t - t0 < span:
            t = clock()
            c = cpu()
            if t - last > 2e-4:
                gaps.append((last, t))
                charged += c - last_cpu
            last = t
            last_cpu = c
            for j, d in enumerate(deadlines):
                if t >= d:
                    late = t - d
                    lateness[j].append(late * 1e3)
                    if late > periods[j]:
                        misses[j] += 1
                    slots[j] = next_slot(slots[j], t, t0, periods[j])
                    deadlines[j] = t0 + slots[j] * periods[j]
        spun += t - t0
        bursts.append((t0, t))
        time.sleep(rest_s)
    out["spun_s"] = spun
    out["gaps"] = gaps
    out["charged_s"] = charged
    out["bursts"] = bursts
    out["lateness_ms"] = lateness
    out["misses"] = misses


def probe_host(*, rates_hz: tuple[float, ...] = (200.0, 1000.0), duration_s: float = 10.0,
               burst_s: float = 0.8, rest_s: float = 0.2, realtime: bool = True) -> dict[str, Any]:
    """Spin for ``duration_s`` at the loop's priority; stalls and the ideal loops' lateness and misses.

    Returns ``spun_s``, ``priority``, ``stalls`` (count of gaps over each of
    :data:`STALL_EDGES_MS`), ``max_stall_ms``, ``stalled_percent`` (time lost
    in gaps over 0.2 ms), ``stall_charged_as_cpu_percent`` (how much of that
    time the kernel charged to the thread as CPU time) and per rate: ``deadlines``, ``lateness_p50_ms``,
    ``lateness_p99_ms``, ``floor_misses`` and ``floor_miss_percent`` (misses
    per deadline reached, the loop benchmark's definition). ``gaps`` and
    ``bursts`` are the raw (start, end) ``perf_counter`` spans, for
    :func:`replay_misses`.
    """
    if not all(math.isfinite(v) for v in (duration_s, burst_s, rest_s)) or duration_s <= 0 or burst_s <= 0 or rest_s < 0:
        raise ValueError(f"need duration_s > 0, burst_s > 0 and rest_s >= 0 (finite), got {duration_s!r}, {burst_s!r}, {rest_s!r}")
    raw: dict[str, Any] = {}
    with gc_out_of_timing():
        th = threading.Thread(target=_spin, args=(rates_hz, duration_s, burst_s, rest_s, realtime, raw),
                              name="host-probe")
        th.start()
        th.join()
    gaps = np.asarray([(b - a) * 1e3 for a, b in raw["gaps"]], dtype=float)
    out: dict[str, Any] = {
        "spun_s": raw["spun_s"],
        "priority": raw["priority"],
        "stalls": {f"over_{edge:g}_ms": int(np.sum(gaps > edge)) for edge in STALL_EDGES_MS},
        "max_stall_ms": float(gaps.max()) if gaps.size else 0.0,
        "stalled_percent": float(100.0 * gaps.sum() / 1e3 / raw["spun_s"]),
        # Near 100: the kernel believed the thread was running (the hypervisor took the vCPU away);
        # near 0: the kernel ran something else (an interrupt, a higher-priority thread).
        "stall_charged_as_cpu_percent": float(100.0 * raw["charged_s"] / (gaps.sum() / 1e3)) if gaps.size else 0.0,
        "rates": [],
        "gaps": raw["gaps"],
        "bursts": raw["bursts"],
    }
    for rate, late, miss in zip(rates_hz, raw["lateness_ms"], raw["misses"], strict=True):
        a = np.asarray(late, dtype=float)
        out["rates"].append({
            "rate_hz": rate,
            "deadlines": int(a.size),
            "lateness_p50_ms": float(np.median(a)),
            "lateness_p99_ms": float(np.percentile(a, 99)),
            "floor_misses": miss,
            "floor_miss_percent": 100.0 * miss / max(1, a.size),
        })
    return out


def replay_misses(probe: dict[str, Any], *, rate_hz: float, compute_ms: float) -> dict[str, float]:
    """Misses of an ideal ``ControlLoop`` whose every tick needs ``compute_ms`` of CPU, replayed on the probe's stalls.

    The loop is replayed over each spin burst of ``probe`` (from
    :func:`probe_host`): a tick is due at each slot of the ideal timeline,
    starts at its deadline or when the stall covering it ends, and runs for
    ``compute_ms`` of CPU, lengthened by every stall it overlaps; it misses
    when it ends after the next deadline, and the slots gone are skipped, as
    in ``sinusim.server.loop``. ``compute_ms = 0`` gives the probe's own floor.
    """
    if not (math.isfinite(compute_ms) and compute_ms >= 0 and rate_hz > 0):
        raise ValueError(f"need compute_ms >= 0 and rate_hz > 0, got {compute_ms!r}, {rate_hz!r}")
    period = 1.0 / rate_hz
    work = compute_ms * 1e-3
    gaps = sorted(probe["gaps"])
    ticks = misses = 0
    for b0, b1 in probe["bursts"]:
        inside = [(a, b) for a, b in gaps if b0 <= a < b1]
        gi = 0
        slot = 1
        while b0 + slot * period + period <= b1:
            deadline = b0 + slot * period
            while gi < len(inside) and inside[gi][1] <= deadline:
                gi += 1
            t = deadline
            need = work
            j = gi
            # Run until `need` CPU time is done; a stall covering t pushes the work past it.
            while True:
                if j < len(inside) and inside[j][0] <= t:
                    t = max(t, inside[j][1])
                    j += 1
                    continue
                nxt = inside[j][0] if j < len(inside) else math.inf
                if t + need <= nxt:
                    t += need
                    break
                need -= nxt - t
                t = nxt
            ticks += 1
            if t > deadline + period:
                misses += 1
                slot = next_slot(slot, t, b0, period)
            else:
                slot += 1
    return {"ticks": ticks, "misses": misses, "miss_percent": 100.0 * misses / max(1, ticks)}
