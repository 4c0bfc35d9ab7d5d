"""Store URLs and SQLAlchemy engines: SQLite (WAL, a file that must stay the same) and PostgreSQL (psycopg 3).

``sqlite:///PATH``: the file is created once, mode 0600, before the first
connection; every later connection opens it with ``mode=rw``, so a
deleted file can never be silently re-created as an empty database, and
:class:`FileIdentity` notices a file deleted or replaced under the server.
Write transactions on SQLite take the lock up front (``BEGIN IMMEDIATE``).

``postgresql://USER:PASSWORD@HOST:PORT/DB`` (or ``postgresql:///DB?host=/run/postgresql``)
goes through psycopg 3, with a connection pool and pre-ping.
"""

from __future__ import annotations

import functools
import json
import os
import sqlite3
import stat
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import Connection, make_url
from sqlalchemy.pool import QueuePool

from sinusim.server.storage.errors import StoreGoneError

EngineName = Literal["sqlite", "postgresql"]
#: The execution option that marks a write transaction (SQLite: BEGIN IMMEDIATE).
WRITE_OPTION = "sinusim_write"
_DB_MODE = 0o600  # the trials of named people: readable by the server's user only
_JSON = functools.partial(json.dumps, allow_nan=False, separators=(",", ":"))


@dataclass(frozen=True)
class StoreUrl:
    """A parsed ``--store`` URL."""

    engine: EngineName
    sqlalchemy_url: str
    path: Path | None  # the SQLite file
    display: str  # for logs and the API: no password


def parse_store_url(url: str) -> StoreUrl:
    """``sqlite:///PATH`` or ``postgresql://...``; ValueError naming the accepted forms otherwise."""
    forms = "sqlite:///PATH or postgresql://USER:PASSWORD@HOST:PORT/DATABASE"
    if url.startswith("sqlite:"):
        prefix = "sqlite:///"
        rest = url[len(prefix):] if url.startswith(prefix) else ""
        path = rest.split("?", 1)[0]
        if not path or path == ":memory:":
            raise ValueError(f"not a sqlite file URL: {url!r} (expected sqlite:///PATH; a file, not :memory:)")
        return StoreUrl("sqlite", url, Path(urllib.parse.unquote(path)), f"sqlite:///{path}")
    scheme = url.split("://", 1)[0] if "://" in url else ""
    if scheme in ("postgresql", "postgres", "postgresql+psycopg"):
        parsed = make_url(url).set(drivername="postgresql+psycopg")
        return StoreUrl("postgresql", parsed.render_as_string(hide_password=False),
                        None, parsed.render_as_string(hide_password=True))
    raise ValueError(f"unsupported store URL {url!r} (expected {forms})")


class FileIdentity:
    """The SQLite file the server opened; :meth:`check` raises StoreGoneError once it is deleted or replaced."""

    def __init__(self, path: Path) -> None:
        self.path = path
        st = path.stat()
        self._key = (st.st_dev, st.st_ino)

    def check(self) -> None:
        try:
            st = self.path.stat()
        except FileNotFoundError:
            raise StoreGoneError(f"database file {self.path} was deleted while the server ran; "
                                 "writes refused, restart the server") from None
        if (st.st_dev, st.st_ino) != self._key:
            raise StoreGoneError(f"database file {self.path} was replaced while the server ran; "
                                 "writes refused, restart the server")


def _private(path: Path) -> None:
    """Make ``path`` (if it exists) readable and writable by its owner only."""
    try:
        if stat.S_IMODE(path.stat().st_mode) != _DB_MODE:
            path.chmod(_DB_MODE)
    except FileNotFoundError:
        pass


def prepare_sqlite_file(path: Path) -> None:
    """Create the database file (mode 0600) and its folder if missing; tighten an existing file's mode.

    SQLite gives its ``-wal`` and ``-shm`` files the mode of the database file.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, _DB_MODE)
    os.close(fd)
    for suffix in ("", "-wal", "-shm"):
        _private(Path(f"{path}{suffix}"))


def _sqlite_engine(path: Path, *, busy_timeout_s: float) -> Engine:
    uri = f"file:{urllib.parse.quote(str(path.resolve()))}?mode=rw"

    def connect() -> sqlite3.Connection:
        # mode=rw: a missing file is an error, never a new empty database.
        db = sqlite3.connect(uri, uri=True, timeout=busy_timeout_s, isolation_level=None, check_same_thread=False)
        db.execute("PRAGMA journal_mode=WAL")
        # NORMAL is durable against a process kill in WAL mode (only an OS crash can drop the last commits).
        db.execute("PRAGMA synchronous=NORMAL")
        db.execute("PRAGMA foreign_keys=ON")
        return db

    engine = create_engine("sqlite+pysqlite://", creator=connect, poolclass=QueuePool, pool_size=8,
                           max_overflow=32, pool_timeout=30, json_serializer=_JSON)

    @event.listens_for(engine, "begin")
    def _begin(conn: Connection) -> None:
        # pysqlite's own transaction handling is off (isolation_level=None); begin here, taking the write
        # lock at once for a write so that a reader never has to upgrade (SQLITE_BUSY without waiting).
        conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get(WRITE_OPTION) else "BEGIN")

    return engine


#: libpq's TCP settings for a lab server across a network: a peer gone silent (a cable pulled, a switch down)
#: fails the connection after ~10 s (unacknowledged data, or 5 s idle + 3 unanswered probes 2 s apart) instead
#: of the kernel's default of minutes to hours, and the store's failure handling takes over. Unix sockets
#: ignore them.
_TCP_LIVENESS = {"keepalives": 1, "keepalives_idle": 5, "keepalives_interval": 2, "keepalives_count": 3,
                 "tcp_user_timeout": 10_000}


def _postgres_engine(url: str, *, busy_timeout_s: float) -> Engine:
    timeout_ms = int(busy_timeout_s * 1000)
    return create_engine(
        url, pool_size=5, max_overflow=20, pool_pre_ping=True, pool_timeout=30, json_serializer=_JSON,
        connect_args={"connect_timeout": max(1, round(busy_timeout_s)), **_TCP_LIVENESS,
                      "options": f"-c lock_timeout={timeout_ms} -c idle_in_transaction_session_timeout=60000"},
    )


def make_engine(url: StoreUrl, *, busy_timeout_s: float = 2.0) -> tuple[Engine, FileIdentity | None]:
    """The engine for ``url``, and for SQLite the identity of its file (created if missing)."""
    if url.path is not None:
        prepare_sqlite_file(url.path)
        return _sqlite_engine(url.path, busy_timeout_s=busy_timeout_s), FileIdentity(url.path)
    return _postgres_engine(url.sqlalchemy_url, busy_timeout_s=busy_timeout_s), None


def dispose_quietly(engine: Engine) -> None:
    """Close the pool's connections (errors of a gone database ignored)."""
    try:
        engine.dispose()
    except Exception:  # noqa: BLE001 - closing what is already broken
        pass
