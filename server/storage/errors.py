"""The store's errors, and the short reason a database failure is reported with.

A failed database operation is never passed on as a driver exception: it
becomes a :class:`StorageError` whose ``reason`` is one short line ("disk
full", "read-only database", ...), which the runtime puts in the trial's
``storage: <reason>`` event and the app answers with 503.
"""

from __future__ import annotations

import errno
import sqlite3

from sqlalchemy import exc as sa_exc


class NotFoundError(KeyError):
    """No row with that key."""


class DuplicateError(ValueError):
    """A row with that unique key exists."""


class RecordError(ValueError):
    """A record that does not validate: refused before it is written, or stored but no longer readable."""


class RunConflictError(RuntimeError):
    """The database refused a start: the trial is not pending, or this station already runs one."""


class StationInUseError(RuntimeError):
    """Another server serves this station now: its heartbeat is fresh (or, on this host, its process lives)."""


class StorageError(RuntimeError):
    """The database cannot be used now; ``reason`` is one line, e.g. ``"disk full"``."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class StoreGoneError(StorageError):
    """The database file was deleted or replaced while the server ran: every access is refused until restart."""


class SchemaTooNewError(StorageError):
    """The database was migrated by a newer SinuSim than this one."""


def _first_line(text: str, limit: int = 200) -> str:
    line = text.strip().splitlines()[0] if text.strip() else "unknown error"
    return line[:limit]


def storage_reason(exc: BaseException) -> str:
    """The one-line reason of a database failure (full, read-only, locked, connection lost, ...)."""
    orig = exc.orig if isinstance(exc, sa_exc.DBAPIError) and exc.orig is not None else exc
    text = str(orig)
    low = text.lower()
    if isinstance(orig, sqlite3.Error):
        code = getattr(orig, "sqlite_errorname", "")
        if code == "SQLITE_FULL" or "database or disk is full" in low:
            return "disk full (database or disk is full)"
        if code.startswith("SQLITE_READONLY") or "readonly database" in low:
            return "read-only database (attempt to write a readonly database)"
        if code.startswith("SQLITE_BUSY") or "database is locked" in low:
            return "database locked by another process (database is locked)"
        if code.startswith("SQLITE_IOERR") or "disk i/o error" in low:
            return f"disk I/O error ({_first_line(text)})"
        if code.startswith("SQLITE_CANTOPEN") or "unable to open database" in low:
            return f"database cannot be opened ({_first_line(text)})"
        return _first_line(text)
    sqlstate = getattr(orig, "sqlstate", None) or ""
    if sqlstate == "53100" or "no space left" in low:
        return f"disk full ({_first_line(text)})"
    if sqlstate == "25006" or "read-only transaction" in low:
        return f"read-only database ({_first_line(text)})"
    if sqlstate.startswith("08") or isinstance(exc, sa_exc.OperationalError) and "connect" in low:
        return f"connection lost ({_first_line(text)})"
    if isinstance(orig, OSError):
        if orig.errno == errno.ENOSPC:
            return "disk full (no space left on device)"
        if orig.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            return f"read-only database ({orig.strerror})"
    return _first_line(text)
