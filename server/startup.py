"""Taking a station at start: the data dir lock, the station's row in the store, then the recovery of its trials.

One server per station. Two checks, in this order, pass before anything
of the store is changed:

1. ``<data dir>/station-<name>.lock``, locked (``flock``, exclusive) for the
   server's lifetime: a second server of the same station on the same data
   dir exits before it opens the store, naming the PID that holds the lock.
   The OS releases the lock when the process dies, even by ``kill -9``.
2. The station's row in the store (:meth:`Store.claim_station`): refused while
   the station's heartbeat is fresh (younger than ``OFFLINE_AFTER_S``) and
   its server may still run: another machine of a shared PostgreSQL claiming
   the same station name, or another data dir on this one.

Only then are the trials the station left ``running`` marked aborted
(:func:`recover_trials`): they belong to a server that is gone.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import zlib
from pathlib import Path
from typing import IO

from sinusim.server.scoring import trial_metrics
from sinusim.server.storage import RecordError, Store

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no lock, the store's check remains
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)


class StationLockedError(RuntimeError):
    """Another process of this machine serves the station from this data dir."""


def lock_path(data_dir: Path, station: str) -> Path:
    """The lock file of ``station`` in ``data_dir``: its name made safe, with a checksum against collisions."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", station)[:60]
    return data_dir / f"station-{safe}-{zlib.crc32(station.encode()):08x}.lock"


class StationLock:
    """The exclusive lock of ``station`` in ``data_dir``, held until :meth:`release` (or the process ends)."""

    def __init__(self, data_dir: Path, station: str) -> None:
        self.path = lock_path(data_dir, station)
        self._file: IO[str] | None = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 - held for life
        if fcntl is None:
            return
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._file.seek(0)
            holder = self._file.read().strip() or "unknown"
            self.release()
            raise StationLockedError(
                f"station {station!r} is already served from --data-dir {data_dir} by process {holder} "
                f"(lock {self.path.name}); stop that server, or start this one with another --station or "
                "--data-dir") from None
        self._file.seek(0)
        self._file.truncate()
        self._file.write(f"{os.getpid()}\n")
        self._file.flush()

    def release(self) -> None:
        """Unlock (the file stays: deleting it would race a starting server)."""
        if self._file is not None:
            with contextlib.suppress(OSError):
                self._file.close()  # closing the last descriptor releases the flock
            self._file = None


def recover_trials(store: Store, *, rate_hz: float) -> list[int]:
    """This station's trials left ``running`` by a dead server: aborted, with metrics from their samples.

    Only after the station is claimed: a live server's running trials are its own.
    """
    ids = store.recover_running()
    for trial_id in ids:
        try:
            trial = store.get_trial(trial_id)
        except RecordError as exc:
            log.error("recovered trial %d has no metrics: %s", trial_id, exc)
            continue
        metrics = trial_metrics(store.samples(trial_id), trial.params, rate_hz=trial.rate_hz or rate_hz)
        if metrics is not None:
            store.set_trial_state(trial_id, "aborted", metrics=metrics)
    return ids
