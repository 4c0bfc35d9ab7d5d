"""Fixed-rate control loop in a worker thread, with timing stats and a deadline watchdog.

Timing is hybrid: the thread sleeps until ``spin_s`` before the deadline
(``time.sleep`` overshoots by up to a scheduler quantum) and spins on
``time.perf_counter`` for the rest. Deadlines lie on the ideal timeline
``t0 + k / rate_hz``; a tick that overruns its slot never delays the
schedule: the missed slots are skipped and counted, and the device keeps
holding the last command it was given (zero-order hold).

Garbage collection stays out of the tick: while the loop runs, the
automatic collector is disabled (``gc`` is process-wide in CPython), the
heap that exists after warm-up is frozen (``gc.freeze``) and the loop
thread runs ``gc.collect(0)`` / ``gc.collect(1)`` / ``gc.collect(2)`` itself
every 20 / 400 / 12000 ticks when the rest of the slot is long enough (or
at 4x that interval regardless, so that a loop without slack still collects). ``sys.setswitchinterval`` is
lowered while running so that the loop thread gets the GIL back quickly
from the web threads; both are restored by ``stop``. The loop thread asks
the OS for a higher priority (Linux, best effort): SCHED_FIFO if allowed,
else niceness -10; ``priority`` says which it got.

Stats are kept in preallocated ring buffers and published as one frozen
:class:`LoopStats` object; readers take the reference (no lock).
"""

from __future__ import annotations

import gc
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

#: Python thread switch interval while the loop runs [s] (CPython default 5 ms).
SWITCH_INTERVAL_S = 0.0005
#: Niceness the loop thread asks for (best effort: needs CAP_SYS_NICE; the web threads keep 0).
LOOP_NICENESS = -10
#: SCHED_FIFO priority of the loop thread (1-99; low: above every normal thread, below kernel RT threads).
LOOP_RT_PRIORITY = 10
#: Ticks before the heap is frozen (the first ticks allocate caches).
WARMUP_TICKS = 50
#: Free time left in a slot needed before a collection is run [s], per generation.
GC_SLACK_S = (0.0008, 0.0015, 0.003)
#: Ticks between collections, per generation.
GC_EVERY_TICKS = (20, 400, 12000)



def raise_thread_priority(*, realtime: bool) -> str:
    """Raise the calling thread's scheduling priority (Linux, best effort); what it got.

    Real-time FIFO first (``realtime``): no other process's thread preempts it
    (the kernel's RT throttling still leaves 5 % to the rest); else niceness;
    else normal priority. Returns ``"SCHED_FIFO 10"``, ``"nice -10"`` or ``"normal"``.
    """
    if realtime:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(LOOP_RT_PRIORITY))  # 0: this thread
            return f"SCHED_FIFO {LOOP_RT_PRIORITY}"
        except (AttributeError, PermissionError, OSError):
            pass
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), LOOP_NICENESS)
        return f"nice {LOOP_NICENESS}"
    except (PermissionError, OSError) as exc:
        log.info("thread runs at normal priority (%s)", exc)
        return "normal"


def next_slot(slot: int, t_s: float, t0_s: float, period_s: float) -> int:
    """The slot after a tick of ``slot`` that ended late at ``t_s``: the slots already gone are skipped.

    The schedule stays on the ideal timeline ``t0_s + k period_s``; missed slots are never replayed.
    """
    return max(slot + 1, math.ceil((t_s - t0_s) / period_s))


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Published timing statistics over the last ``window`` ticks (times in ms).

    ``period_error`` is how late a tick started after its deadline; ``compute``
    how long the tick callback ran; a deadline miss is a tick that ended after
    the next deadline.
    """

    rate_hz: float
    ticks: int
    period_error_p50_ms: float
    period_error_p99_ms: float
    compute_p50_ms: float
    compute_p99_ms: float
    deadline_misses: int
    consecutive_misses: int
    watchdog_tripped: bool
    watchdog_reason: str


class ControlLoop:
    """Call ``tick(index, t_s)`` at ``rate_hz`` in a worker thread.

    Parameters
    ----------
    tick : callable
        ``tick(index, t_s)``: ``index`` is the slot number since ``start``
        (skipped slots are not called), ``t_s`` the monotonic
        (``time.perf_counter``) wake-up time [s]. Exceptions are logged and
        count as a miss; the loop keeps running.
    rate_hz : float
        Loop rate [Hz], 1-5000.
    miss_threshold : int
        Consecutive deadline misses that trip the watchdog.
    on_watchdog : callable, optional
        Called once, from the loop thread, with the reason when the watchdog trips.
    spin_s : float
        Busy-wait span before each deadline [s].
    window : int
        Ticks in the statistics ring buffers.
    publish_every_s : float
        How often the stats snapshot is refreshed [s].
    realtime : bool
        Ask for SCHED_FIFO before niceness (see the module docstring).
    """

    def __init__(
        self,
        tick: Callable[[int, float], None],
        *,
        rate_hz: float,
        miss_threshold: int = 20,
        on_watchdog: Callable[[str], None] | None = None,
        spin_s: float = 0.0004,
        window: int = 2048,
        publish_every_s: float = 0.05,
        realtime: bool = True,
    ) -> None:
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 5000.0):
            raise ValueError(f"rate_hz must be within 1-5000 Hz, got {rate_hz!r}")
        if miss_threshold < 1:
            raise ValueError(f"miss_threshold must be >= 1, got {miss_threshold!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.miss_threshold = int(miss_threshold)
        self._tick = tick
        self._on_watchdog = on_watchdog
        self._spin_s = spin_s
        self._publish_every = max(1, int(publish_every_s * self.rate_hz))
        self._period_err_ms = np.zeros(window)
        self._compute_ms = np.zeros(window)
        self._n = 0  # ticks run
        self._misses = 0
        self._consecutive = 0
        self._tripped = False
        self._reason = ""
        self._gc_last = [0, 0, 0]  # tick of the last collection, per generation
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._saved_switch_s = sys.getswitchinterval()
        self._saved_gc = gc.isenabled()
        self.realtime = realtime
        self.priority = "not started"  # the scheduling the loop thread got (set by the thread)
        self._stats = self._compute_stats()

    # -- public ------------------------------------------------------------------
    def start(self) -> None:
        """Start the worker thread (no-op when running)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._saved_switch_s = sys.getswitchinterval()
        self._saved_gc = gc.isenabled()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        gc.disable()
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop after the current tick and restore the interpreter settings."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout_s)
        if thread.is_alive():
            log.error("control loop did not stop within %.2f s", timeout_s)
        self._thread = None
        sys.setswitchinterval(self._saved_switch_s)
        if self._saved_gc:
            gc.enable()
        self._stats = self._compute_stats()

    @property
    def running(self) -> bool:
        return self._thread is not None

    def stats(self) -> LoopStats:
        """The latest published snapshot (never blocks)."""
        return self._stats

    def rearm_watchdog(self) -> None:
        """Clear a tripped watchdog (the caller decides it is safe to output force again)."""
        self._consecutive = 0
        self._tripped = False
        self._reason = ""
        self._stats = self._compute_stats()

    # -- internals ---------------------------------------------------------------
    def _compute_stats(self) -> LoopStats:
        n = min(self._n, self._compute_ms.shape[0])
        if n:
            err = np.percentile(self._period_err_ms[:n], (50, 99))
            comp = np.percentile(self._compute_ms[:n], (50, 99))
        else:
            err = comp = (0.0, 0.0)
        return LoopStats(
            rate_hz=self.rate_hz,
            ticks=self._n,
            period_error_p50_ms=float(err[0]),
            period_error_p99_ms=float(err[1]),
            compute_p50_ms=float(comp[0]),
            compute_p99_ms=float(comp[1]),
            deadline_misses=self._misses,
            consecutive_misses=self._consecutive,
            watchdog_tripped=self._tripped,
            watchdog_reason=self._reason,
        )

    def _wait_until(self, deadline: float) -> None:
        remaining = deadline - time.perf_counter()
        if remaining > self._spin_s:
            time.sleep(remaining - self._spin_s)
        while time.perf_counter() < deadline:
            pass

    def _collect_if_slack(self, next_deadline: float) -> None:
        slack = next_deadline - time.perf_counter()
        for gen in (2, 1, 0):
            since = self._n - self._gc_last[gen]
            # Overdue collections run anyway, so that a loop without slack cannot grow the heap forever.
            if since >= GC_EVERY_TICKS[gen] and (slack > GC_SLACK_S[gen] or since >= 4 * GC_EVERY_TICKS[gen]):
                gc.collect(gen)
                for younger in range(gen + 1):
                    self._gc_last[younger] = self._n
                return

    def _trip(self) -> None:
        self._tripped = True
        self._reason = (
            f"{self._consecutive} consecutive deadline misses at {self.rate_hz:g} Hz "
            f"(last tick {self._compute_ms[(self._n - 1) % self._compute_ms.shape[0]]:.1f} ms, "
            f"period {self.period_s * 1e3:.1f} ms)"
        )
        log.error("watchdog: %s", self._reason)
        self._stats = self._compute_stats()
        if self._on_watchdog is not None:
            try:
                self._on_watchdog(self._reason)
            except Exception:  # noqa: BLE001 - the loop must survive a bad callback
                log.exception("on_watchdog callback failed")

    def _run(self) -> None:
        self.priority = raise_thread_priority(realtime=self.realtime)
        period = self.period_s
        size = self._compute_ms.shape[0]
        t0 = time.perf_counter() + period
        slot = 0
        while not self._stop.is_set():
            deadline = t0 + slot * period
            self._wait_until(deadline)
            t_wake = time.perf_counter()
            failed = False
            try:
                self._tick(slot, t_wake)
            except BaseException as exc:  # noqa: BLE001 - a tick error is a miss, never a dead loop
                if isinstance(exc, (KeyboardInterrupt, SystemExit)):  # a Rust panic (a BaseException) is an error
                    raise
                log.exception("control tick %d failed", slot)
                failed = True
            t_end = time.perf_counter()
            i = self._n % size
            self._period_err_ms[i] = (t_wake - deadline) * 1e3
            self._compute_ms[i] = (t_end - t_wake) * 1e3
            self._n += 1
            next_deadline = deadline + period
            if failed or t_end > next_deadline:
                self._misses += 1
                self._consecutive += 1
                slot = next_slot(slot, t_end, t0, period)
                if self._consecutive >= self.miss_threshold and not self._tripped:
                    self._trip()
            else:
                self._consecutive = 0
                slot += 1
                if self._n == WARMUP_TICKS:
                    gc.freeze()
            self._collect_if_slack(t0 + slot * period)
            if self._n % self._publish_every == 0:
                self._stats = self._compute_stats()
