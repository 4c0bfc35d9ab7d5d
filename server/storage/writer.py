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
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from sinusim.server.schemas import EventCreate, SampleRow
from sinusim.server.storage.errors import RecordError, StorageError

log = logging.getLogger("sinusim.server.storage")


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
        ``on_fault(reason)``, called in the writer thread at the first failure of an incident.
    """

    def __init__(self, store: BatchSink, *, flush_every_s: float = 0.01, retry_every_s: float = 1.0,
                 on_fault: Callable[[str], None] | None = None) -> None:
        if not 0 < flush_every_s <= 0.05:
            raise ValueError(f"flush_every_s must be within (0, 0.05] s, got {flush_every_s!r}")
        if not 0 < retry_every_s <= 60:
            raise ValueError(f"retry_every_s must be within (0, 60] s, got {retry_every_s!r}")
        self._store = store
        self._flush_every_s = flush_every_s
        self._retry_every_s = retry_every_s
        self.on_fault = on_fault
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
        self.fault = ""  # the reason of the incident in progress, "" when writes succeed
        self.dropped = 0  # samples that could not validate (logged)

    @property
    def pending(self) -> int:
        """Samples queued or waiting for a retry."""
        return len(self._queue) + sum(len(rows) for rows in self._samples.values())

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
        """Queue one sample (called from the control thread; O(1), no I/O)."""
        self._queue.append(("s", (trial_id, row)))

    def append_event(self, event: EventCreate) -> None:
        self._queue.append(("e", event))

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
            else:
                self._events.append(item)

    def _drain(self) -> None:
        with self._drain_lock:
            self._take_queue()
            if not (self._samples or self._events) or time.monotonic() < self._retry_at:
                return
            batch = {tid: (self._steps.get(tid, 0), rows) for tid, rows in self._samples.items()}
            try:
                self._store.add_batch(batch, self._events)
            except StorageError as exc:
                self._retry_at = time.monotonic() + self._retry_every_s
                if not self.fault:
                    self.fault = exc.reason
                    if self.on_fault is not None:
                        self.on_fault(exc.reason)
                return
            except RecordError as exc:
                self.dropped += sum(len(rows) for rows in self._samples.values())
                log.error("sample writer: batch dropped, it does not validate: %s", exc)
            else:
                for tid, (first, rows) in batch.items():
                    self._steps[tid] = first + len(rows)
                self.fault = ""
            self._samples, self._events = {}, []

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self._flush_every_s)
            self._wake.clear()
            self._drain()
            with self._flushed:
                self._generation += 1
                self._flushed.notify_all()
