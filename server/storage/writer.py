"""The sample writer: the control thread's samples and events, batched into the store off the loop thread.

``append_sample`` / ``append_event`` only append to a deque (O(1), no I/O);
a writer thread commits what accumulated every ``flush_every_s`` (<= 50 ms)
in one transaction, so a hard kill loses at most that much.

When a commit fails (disk full, read-only or locked database, lost
connection, file deleted), the batch is kept and retried every
``retry_every_s``; the first failure of an incident calls ``on_fault(reason)``
once (the runtime aborts the trial with a ``storage: <reason>`` event), and
the store logs one line. Nothing accepted is dropped, except a batch that
cannot validate (never expected: the loop makes the rows), which is logged.

Any other error (a trial deleted under the writer is an ``IntegrityError``,
or a bug) never ends the thread: the batch is written trial by trial, the
rows of a trial that still fail are dropped and counted, and ``on_lost(reason,
trial_id)`` ends that trial if it is recording. At most ``max_pending``
samples wait (a database call that hangs); beyond that they are dropped and
counted, and ``on_fault`` is called once. :attr:`SampleWriter.problem` says
what ``/api/health`` reports: the failure in progress, or rows dropped in the
last ``REPORT_DROPS_S``.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from sinusim.server.schemas import EventCreate, SampleRow
from sinusim.server.storage.errors import RecordError, StorageError

log = logging.getLogger("sinusim.server.storage")

#: Samples waiting at most (1 min at 1 kHz): beyond, the control thread drops them (counted) instead of queueing.
MAX_PENDING = 60_000
#: Events may exceed MAX_PENDING by this many: the closing event of a trial still fits.
EVENT_SLACK = 1_000
#: How long health reports rows the writer dropped [s].
REPORT_DROPS_S = 60.0
#: A write still in progress after this long is reported as a database that does not answer [s].
ANSWER_WITHIN_S = 5.0


class BatchSink(Protocol):
    def add_batch(self, new_samples: dict[int, tuple[int, list[SampleRow]]], new_events: list[EventCreate]) -> None:
        ...


class SampleWriter:
    """Batches samples and events from the control thread into the store.

    Parameters
    ----------
    store : BatchSink
        Where batches go (``Store.add_batch``).
    flush_every_s : float
        Commit period, within (0, 0.05] s.
    retry_every_s : float
        Retry period of a failed batch [s].
    on_fault : callable, optional
        ``on_fault(reason)``, called at the first failure of an incident: in the writer thread, or in the
        control thread when the queue is full.
    on_lost : callable, optional
        ``on_lost(reason, trial_id)``, called in the writer thread when a trial's rows were dropped.
    max_pending : int
        Samples that may wait (queued or retried) before new ones are dropped.
    """

    def __init__(self, store: BatchSink, *, flush_every_s: float = 0.01, retry_every_s: float = 1.0,
                 on_fault: Callable[[str], None] | None = None,
                 on_lost: Callable[[str, int], None] | None = None, max_pending: int = MAX_PENDING) -> None:
        if not 0 < flush_every_s <= 0.05:
            raise ValueError(f"flush_every_s must be within (0, 0.05] s, got {flush_every_s!r}")
        if not 0 < retry_every_s <= 60:
            raise ValueError(f"retry_every_s must be within (0, 60] s, got {retry_every_s!r}")
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending!r}")
        self._store = store
        self._flush_every_s = flush_every_s
        self._retry_every_s = retry_every_s
        self._max_pending = max_pending
        self.on_fault = on_fault
        self.on_lost = on_lost
        self._queue: collections.deque[tuple[str, Any]] = collections.deque()
        self._samples: dict[int, list[SampleRow]] = {}
        self._events: list[EventCreate] = []
        self._steps: dict[int, int] = {}
        self._retry_at = 0.0
        self._drain_lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._flushed = threading.Condition()
        self._generation = 0
        self._thread: threading.Thread | None = None
        self._held = 0  # samples in self._samples (taken from the queue, waiting for their commit)
        self._full = False  # the queue is full: samples are being dropped
        self.fault = ""  # the reason of the incident in progress, "" when writes succeed
        self.dropped = 0  # samples not written (invalid, unwritable or over max_pending), since start (logged)
        self.dropped_events = 0
        self._last_drop = ""  # why the latest were dropped
        self._last_drop_at = -math.inf  # time.monotonic() of it
        self._busy_since = math.inf  # time.monotonic() when the write in progress began

    @property
    def pending(self) -> int:
        """Samples queued or waiting for a retry."""
        return len(self._queue) + self._held

    @property
    def problem(self) -> str:
        """What health reports ('' when fine): the failure in progress, or rows dropped in the last REPORT_DROPS_S."""
        parts = [self.fault] if self.fault else []
        waited = time.monotonic() - self._busy_since
        if waited > ANSWER_WITHIN_S:  # a database that hangs raises nothing: say so while it lasts
            parts.append(f"the database has not answered a write for {waited:.0f} s ({self.pending} samples waiting)")
        if self.dropped_events + self.dropped and time.monotonic() - self._last_drop_at <= REPORT_DROPS_S:
            parts.append(f"{self.dropped} samples and {self.dropped_events} events not recorded since start "
                         f"(latest: {self._last_drop})")
        return "; ".join(parts)

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sample-writer", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Write everything queued (one last try if the store fails), then end the thread."""
        if self._thread is not None:
            self._stop.set()
            self._wake.set()
            self._thread.join(5.0)
            self._thread = None
        self._retry_at = 0.0
        self._drain()
        if self.pending or self._events:
            log.error("sample writer stopped with %d samples and %d events not written: storage: %s",
                      self.pending, len(self._events), self.fault)

    def append_sample(self, trial_id: int, row: SampleRow) -> None:
        """Queue one sample (called from the control thread; O(1), no I/O); dropped, counted, when full."""
        if len(self._queue) + self._held >= self._max_pending:
            self._overflow(1, 0)
            return
        self._queue.append(("s", (trial_id, row)))

    def append_event(self, event: EventCreate) -> None:
        if len(self._queue) + self._held >= self._max_pending + EVENT_SLACK:
            self._overflow(0, 1)
            return
        self._queue.append(("e", event))

    def _overflow(self, samples: int, events: int) -> None:
        """The queue is full (the database has not taken a batch for a long time): count; alarm once."""
        self.dropped += samples
        self.dropped_events += events
        self._last_drop_at = time.monotonic()
        if not self._full:
            self._full = True
            self._last_drop = f"more than {self._max_pending} samples waiting for the database: dropped"
            log.error("sample writer: %s", self._last_drop)
            if self.on_fault is not None:
                self.on_fault(self._last_drop)

    def _lost(self, trial_id: int, rows: int, events: int, reason: str) -> None:
        self.dropped += rows
        self.dropped_events += events
        self._last_drop, self._last_drop_at = f"trial {trial_id}: {reason}", time.monotonic()
        log.error("sample writer: %d samples and %d events of trial %d dropped: %s", rows, events, trial_id, reason)
        if self.on_lost is not None:
            self.on_lost(reason, trial_id)

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Block until everything queued before the call is committed; False if not (a fault, or the timeout)."""
        if self._thread is None:
            self._drain()
            return not self.fault
        with self._flushed:
            target = self._generation + 2  # the batch in progress may predate the call
            self._wake.set()
            self._flushed.wait_for(lambda: self._generation >= target or bool(self.fault), timeout_s)
            return self._generation >= target and not self.fault

    def _take_queue(self) -> None:
        while self._queue:
            kind, item = self._queue.popleft()
            if kind == "s":
                self._samples.setdefault(item[0], []).append(item[1])
                self._held += 1
            else:
                self._events.append(item)

    def _drain(self) -> None:
        with self._drain_lock:
            self._take_queue()
            if not (self._samples or self._events) or time.monotonic() < self._retry_at:
                return
            batch = {tid: (self._steps.get(tid, 0), rows) for tid, rows in self._samples.items()}
            self._busy_since = time.monotonic()
            try:
                self._store.add_batch(batch, self._events)
            except StorageError as exc:
                self._failing(exc.reason)
                return
            except RecordError as exc:
                self.dropped += self._held
                self._last_drop, self._last_drop_at = f"a batch does not validate: {exc}", time.monotonic()
                log.error("sample writer: batch dropped, it does not validate: %s", exc)
            except Exception as exc:  # noqa: BLE001 - e.g. IntegrityError: a trial deleted under us
                if not self._write_apart(batch, exc):
                    return
            else:
                self._written(batch)
            finally:
                self._busy_since = math.inf
            self._samples, self._events, self._held = {}, [], 0
            if self._full and len(self._queue) < self._max_pending // 2:
                self._full = False

    def _failing(self, reason: str) -> None:
        """A transient failure (disk full, locked, connection lost): the batch is kept for the retry."""
        self._retry_at = time.monotonic() + self._retry_every_s
        if not self.fault:
            self.fault = reason
            if self.on_fault is not None:
                self.on_fault(reason)

    def _written(self, batch: dict[int, tuple[int, list[SampleRow]]]) -> None:
        for tid, (first, rows) in batch.items():
            self._steps[tid] = first + len(rows)
        self.fault = ""

    def _write_apart(self, batch: dict[int, tuple[int, list[SampleRow]]], error: Exception) -> bool:
        """The batch failed on a non-transient error: each trial's part alone, dropping the parts that still
        fail. False if a transient failure came up (what is left is kept for the retry)."""
        log.warning("sample writer: a batch failed (%s); writing it trial by trial", _one_line(error))
        events_of: dict[int, list[EventCreate]] = {}
        for e in self._events:
            events_of.setdefault(e.trial_id, []).append(e)
        for tid in list(dict.fromkeys([*batch, *events_of])):
            part = {tid: batch[tid]} if tid in batch else {}
            try:
                self._store.add_batch(part, events_of.get(tid, []))
            except StorageError as exc:
                self._failing(exc.reason)
                return False
            except Exception as exc:  # noqa: BLE001 - this trial's rows cannot be written: drop them, go on
                self._lost(tid, len(part[tid][1]) if part else 0, len(events_of.get(tid, [])), _one_line(exc))
            else:
                self._written(part)
            if tid in self._samples:
                self._held -= len(self._samples.pop(tid))
            self._events = [e for e in self._events if e.trial_id != tid]
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self._flush_every_s)
            self._wake.clear()
            try:
                self._drain()
            except Exception as exc:  # noqa: BLE001 - the thread must not die (a bug): report, keep going
                fault = f"sample writer error: {_one_line(exc)}"
                if fault != self.fault:
                    log.exception("sample writer: unexpected error; retrying every %g s", self._retry_every_s)
                self.fault, self._retry_at = fault, time.monotonic() + self._retry_every_s
            with self._flushed:
                self._generation += 1
                self._flushed.notify_all()


def _one_line(exc: BaseException) -> str:
    """The first line of an exception's text (a driver error spans several), with its type."""
    text = str(getattr(exc, "orig", None) or exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200] if text else ''}"
