"""The store's connection to its database: read and write transactions, failure incidents, validation.

Every database failure becomes a :class:`StorageError` with a one-line
reason. The first failure of an incident is logged once (one line, no
traceback) and makes :meth:`StoreBase.status` ``fault``; a write that
succeeds ``RECOVER_AFTER_S`` after the last failure ends the incident (logged
once): a small write that still fits on a nearly full disk does not. A SQLite file deleted or
replaced under the server is permanent: every later call raises
:class:`StoreGoneError` until the server restarts on a good file.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Literal, TypeVar

from pydantic import BaseModel, ValidationError
from sqlalchemy import Connection
from sqlalchemy import exc as sa_exc

from sinusim.server.storage.engine import WRITE_OPTION, dispose_quietly, make_engine, parse_store_url
from sinusim.server.storage.errors import RecordError, StorageError, StoreGoneError, storage_reason
from sinusim.server.storage.migrate import upgrade_to_head
from sinusim.server.storage.types import MAX_ROW_ID

log = logging.getLogger("sinusim.server.storage")
RECOVER_AFTER_S = 2.0
M = TypeVar("M", bound=BaseModel)


def utc_now() -> datetime:
    return datetime.now(UTC)


def valid_id(row_id: int) -> bool:
    """Whether ``row_id`` can be a row id (1 .. 2^63-1); others are simply not found."""
    return 1 <= row_id <= MAX_ROW_ID


def validated(model: type[M], data: object, what: str, *, context: dict[str, object] | None = None) -> M:
    """``model`` of ``data``, or RecordError naming the record and its first bad field."""
    try:
        return model.model_validate(data, context=context)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(root)"
        raise RecordError(f"{what} does not validate: {where}: {first['msg']} "
                          f"({exc.error_count()} error{'s' if exc.error_count() > 1 else ''})") from None


@dataclass(frozen=True)
class StorageStatus:
    """What ``/api/health`` reports of the store."""

    state: Literal["ok", "fault"]
    reason: str
    engine: str
    url: str
    station: str
    since: datetime | None


class StoreBase:
    """The engine, the station this process writes as, and the transactions of the repository.

    Parameters
    ----------
    url : str
        ``sqlite:///PATH`` or ``postgresql://...``.
    station : str
        Name this process records in its trials, events and calibrations.
    busy_timeout_s : float
        How long a write waits for a lock held by another process before it fails [s].
    """

    def __init__(self, url: str, *, station: str, busy_timeout_s: float = 2.0) -> None:
        if not 1 <= len(station) <= 100:
            raise ValueError(f"station must be 1-100 characters, got {station!r}")
        self.url = parse_store_url(url)
        self.station = station
        self._claim: tuple[str, int] | None = None  # (host, pid) once this server claimed its station's row
        self._lost_claim = False
        self.engine, self._identity = make_engine(self.url, busy_timeout_s=busy_timeout_s)
        # SQLite has one writer: our own threads queue here instead of spinning on SQLITE_BUSY.
        self._write_lock: contextlib.AbstractContextManager[object] = (
            threading.Lock() if self.url.engine == "sqlite" else contextlib.nullcontext())
        self._writes = self.engine.execution_options(**{WRITE_OPTION: True})
        self._incident = ""
        self._incident_since: datetime | None = None
        self._last_failure = 0.0  # time.monotonic() of the last failed call
        self._gone = ""
        self._status_lock = threading.Lock()
        try:
            self.revision_before, self.revision = upgrade_to_head(self.engine, display=self.url.display)
        except sa_exc.DBAPIError as exc:
            dispose_quietly(self.engine)
            raise StorageError(f"cannot open {self.url.display}: {storage_reason(exc)}") from exc
        except StorageError:
            dispose_quietly(self.engine)
            raise

    # -- failures ------------------------------------------------------------------------
    def _guard(self) -> None:
        """Raise StoreGoneError if the SQLite file is not the one opened (checked on every call: one stat)."""
        if self._gone:
            raise StoreGoneError(self._gone)
        if self._identity is not None:
            try:
                self._identity.check()
            except StoreGoneError as exc:
                with self._status_lock:
                    if not self._gone:
                        self._gone = exc.reason
                        self._incident, self._incident_since = exc.reason, utc_now()
                        log.error("storage fault: %s", exc.reason)
                raise

    def _failed(self, exc: sa_exc.DBAPIError) -> StorageError:
        """The StorageError of a database failure; the first of an incident is logged, in one line."""
        try:
            self._guard()  # a vanished file explains the failure better than the driver does
        except StoreGoneError as gone:
            return gone
        reason = storage_reason(exc)
        self._last_failure = time.monotonic()
        with self._status_lock:
            if not self._incident:
                self._incident, self._incident_since = reason, utc_now()
                log.error("storage fault: %s (%s)", reason, self.url.display)
        return StorageError(reason)

    def _succeeded(self) -> None:
        if self._incident and not self._gone and time.monotonic() - self._last_failure >= RECOVER_AFTER_S:
            with self._status_lock:
                if self._incident and not self._gone:
                    log.warning("storage recovered (was: %s)", self._incident)
                    self._incident, self._incident_since = "", None

    def status(self) -> StorageStatus:
        """The store's state now, without a database round trip (a stat of the SQLite file)."""
        with contextlib.suppress(StoreGoneError):
            self._guard()
        reason = self._incident
        return StorageStatus("fault" if reason else "ok", reason, self.url.engine, self.url.display,
                             self.station, self._incident_since)

    # -- transactions ----------------------------------------------------------------------
    @contextlib.contextmanager
    def _read(self) -> Iterator[Connection]:
        self._guard()
        try:
            with self.engine.connect() as conn:
                yield conn
        except sa_exc.DBAPIError as exc:
            raise self._failed(exc) from exc

    @contextlib.contextmanager
    def _write(self) -> Iterator[Connection]:
        """One write transaction: committed when the block ends, rolled back, leaving nothing, if it raises.

        An ``IntegrityError`` is passed on as it is, for the caller to name the constraint.
        """
        self._guard()
        with self._write_lock:
            try:
                with self._writes.begin() as conn:
                    yield conn
            except sa_exc.IntegrityError:
                raise
            except sa_exc.DBAPIError as exc:
                raise self._failed(exc) from exc
        self._succeeded()

    def _running_elsewhere(self, conn: Connection, trial_id: int, station: str) -> str:
        """Why ``trial_id``, running on another ``station``, cannot be closed or deleted here (``StationsRepo``
        names whether that station is online)."""
        return f"trial {trial_id} is running on station {station}: stop or abort it there"

    def close(self) -> None:
        """Close the pooled connections."""
        dispose_quietly(self.engine)
