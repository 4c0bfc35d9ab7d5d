"""Trial, event, sample and preset storage behind a repository chosen from a URL.

``open_store("sqlite:///path/to.db")`` returns a :class:`SqliteStore`
(WAL journal, one connection per thread). Callers only use the methods of
:class:`SqliteStore`; another backend (e.g. ``postgresql://``) would add a
class with the same methods and a branch in :func:`open_store`.

Samples reach the database through :class:`SampleWriter`: the control
thread appends to an unbounded deque (never waits on disk) and a writer
thread commits the batch every ``flush_every_s`` (<= 50 ms), so a hard kill
loses at most the last ~``flush_every_s`` of samples.
"""

from __future__ import annotations

import collections
import logging
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sinusim.controller.params import RigParams
from sinusim.server.schemas import (
    SAMPLE_FIELDS,
    ArmCalibrationPublic,
    EventCreate,
    EventPublic,
    PresetPublic,
    SampleRow,
    SubjectCreate,
    SubjectPublic,
    TrialCreate,
    TrialMetrics,
    TrialPublic,
)

log = logging.getLogger(__name__)

RESTART_EVENT = "server restarted while running"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS trials (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    subject TEXT NOT NULL, condition TEXT NOT NULL, notes TEXT NOT NULL,
    state TEXT NOT NULL, created_at TEXT NOT NULL, started_at TEXT, ended_at TEXT,
    params TEXT NOT NULL, metrics TEXT
);
CREATE INDEX IF NOT EXISTS trials_subject ON trials(subject);
CREATE INDEX IF NOT EXISTS trials_state ON trials(state);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trial_id INTEGER NOT NULL REFERENCES trials(id) ON DELETE CASCADE,
    t REAL NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_trial ON events(trial_id);
CREATE TABLE IF NOT EXISTS samples (
    trial_id INTEGER NOT NULL REFERENCES trials(id) ON DELETE CASCADE,
    step INTEGER NOT NULL,
    t REAL NOT NULL, position_m REAL, reference_m REAL, force_n REAL, u_n REAL,
    u_requested_n REAL, region INTEGER, phase TEXT, tissue_force_n REAL, solve_ms REAL, status TEXT,
    PRIMARY KEY (trial_id, step)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS presets (
    name TEXT PRIMARY KEY, created_at TEXT NOT NULL, params TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS subjects (
    id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL UNIQUE, arm_params TEXT NOT NULL  -- calibration JSON or null
);
"""

_TRIAL_COLUMNS = "id, subject, condition, notes, state, created_at, started_at, ended_at, params, metrics"


def utc_now() -> datetime:
    return datetime.now(UTC)


def _iso(value: datetime | None) -> str | None:
    return value.isoformat() if value is not None else None


def _sqlite_path(url: str) -> Path:
    prefix = "sqlite:///"
    if not url.startswith(prefix) or len(url) == len(prefix):
        raise ValueError(f"not a sqlite URL: {url!r} (expected sqlite:///PATH)")
    return Path(url[len(prefix):])


class NotFoundError(KeyError):
    """No row with that key."""


class DuplicateError(ValueError):
    """A row with that unique key exists."""


class SqliteStore:
    """SQLite repository (WAL); safe to call from any thread.

    Parameters
    ----------
    path : Path
        Database file; its directory is created.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._write_lock = threading.Lock()
        with self._write_lock:
            self._db().executescript(_SCHEMA)  # executescript manages its own transaction

    # -- connections ------------------------------------------------------------
    def _db(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=10.0, isolation_level=None, check_same_thread=False)
            db.execute("PRAGMA journal_mode=WAL")
            # NORMAL is durable against a process kill in WAL mode (only an OS crash can drop the tail).
            db.execute("PRAGMA synchronous=NORMAL")
            db.execute("PRAGMA foreign_keys=ON")
            self._local.db = db
        return db

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        db = self._db()
        with self._write_lock:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    def close(self) -> None:
        """Close this thread's connection (others close when their thread ends)."""
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None

    # -- trials -----------------------------------------------------------------
    def create_trial(self, data: TrialCreate, params: RigParams) -> TrialPublic:
        now = utc_now()
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO trials (subject, condition, notes, state, created_at, params) VALUES (?, ?, ?, 'pending', ?, ?)",
                (data.subject, data.condition, data.notes, _iso(now), params.model_dump_json()),
            )
            trial_id = int(cur.lastrowid or 0)
        return self.get_trial(trial_id)

    def _trial_from_row(self, row: Sequence[Any], *, with_events: bool = True) -> TrialPublic:
        trial_id = int(row[0])
        count = self._db().execute("SELECT COUNT(*) FROM samples WHERE trial_id = ?", (trial_id,)).fetchone()[0]
        return TrialPublic(
            id=trial_id,
            subject=row[1],
            condition=row[2],
            notes=row[3],
            state=row[4],
            created_at=datetime.fromisoformat(row[5]),
            started_at=datetime.fromisoformat(row[6]) if row[6] else None,
            ended_at=datetime.fromisoformat(row[7]) if row[7] else None,
            params=RigParams.model_validate_json(row[8]),
            metrics=TrialMetrics.model_validate_json(row[9]) if row[9] else None,
            events=self.events(trial_id) if with_events else [],
            sample_count=int(count),
        )

    def get_trial(self, trial_id: int) -> TrialPublic:
        row = self._db().execute(f"SELECT {_TRIAL_COLUMNS} FROM trials WHERE id = ?", (trial_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"trial {trial_id} not found")
        return self._trial_from_row(row)

    def list_trials(
        self,
        *,
        subject: str | None = None,
        state: str | None = None,
        since: datetime | None = None,
        until: datetime | None = None,
        offset: int = 0,
        limit: int = 50,
    ) -> tuple[list[TrialPublic], int]:
        """A page of trials, newest first, and the total count matching the filters."""
        where, args = [], []
        for clause, value in (
            ("subject = ?", subject),
            ("state = ?", state),
            ("created_at >= ?", _iso(since)),
            ("created_at < ?", _iso(until)),
        ):
            if value is not None:
                where.append(clause)
                args.append(value)
        sql_where = f" WHERE {' AND '.join(where)}" if where else ""
        db = self._db()
        total = db.execute(f"SELECT COUNT(*) FROM trials{sql_where}", args).fetchone()[0]
        rows = db.execute(
            f"SELECT {_TRIAL_COLUMNS} FROM trials{sql_where} ORDER BY id DESC LIMIT ? OFFSET ?", [*args, limit, offset]
        ).fetchall()
        return [self._trial_from_row(r) for r in rows], int(total)

    def running_trial_id(self) -> int | None:
        row = self._db().execute("SELECT id FROM trials WHERE state = 'running' LIMIT 1").fetchone()
        return int(row[0]) if row else None

    def set_trial_state(
        self,
        trial_id: int,
        state: str,
        *,
        started_at: datetime | None = None,
        ended_at: datetime | None = None,
        metrics: TrialMetrics | None = None,
        params: RigParams | None = None,
    ) -> None:
        sets, args = ["state = ?"], [state]
        for column, value in (
            ("started_at", _iso(started_at)),
            ("ended_at", _iso(ended_at)),
            ("metrics", metrics.model_dump_json() if metrics is not None else None),
            ("params", params.model_dump_json() if params is not None else None),
        ):
            if value is not None:
                sets.append(f"{column} = ?")
                args.append(value)
        with self._tx() as db:
            cur = db.execute(f"UPDATE trials SET {', '.join(sets)} WHERE id = ?", [*args, trial_id])
            if cur.rowcount == 0:
                raise NotFoundError(f"trial {trial_id} not found")

    def delete_trial(self, trial_id: int) -> None:
        with self._tx() as db:
            if db.execute("DELETE FROM trials WHERE id = ?", (trial_id,)).rowcount == 0:
                raise NotFoundError(f"trial {trial_id} not found")

    def recover_running(self) -> list[int]:
        """Mark trials left ``running`` by a dead server ``aborted`` (samples kept); their ids."""
        ids = [int(r[0]) for r in self._db().execute("SELECT id FROM trials WHERE state = 'running'").fetchall()]
        now = utc_now()
        with self._tx() as db:
            for trial_id in ids:
                last = db.execute("SELECT MAX(t) FROM samples WHERE trial_id = ?", (trial_id,)).fetchone()[0]
                db.execute("UPDATE trials SET state = 'aborted', ended_at = ? WHERE id = ?", (_iso(now), trial_id))
                db.execute(
                    "INSERT INTO events (trial_id, t, kind, detail) VALUES (?, ?, 'aborted', ?)",
                    (trial_id, float(last or 0.0), RESTART_EVENT),
                )
        return ids

    # -- events and samples ----------------------------------------------------------
    def add_events(self, events: Sequence[EventCreate]) -> None:
        with self._tx() as db:
            db.executemany(
                "INSERT INTO events (trial_id, t, kind, detail) VALUES (?, ?, ?, ?)",
                [(e.trial_id, e.t, e.kind, e.detail) for e in events],
            )

    def events(self, trial_id: int) -> list[EventPublic]:
        rows = self._db().execute(
            "SELECT t, kind, detail FROM events WHERE trial_id = ? ORDER BY t, id", (trial_id,)
        ).fetchall()
        return [EventPublic(t=r[0], kind=r[1], detail=r[2]) for r in rows]

    def add_samples(self, trial_id: int, first_step: int, rows: Sequence[SampleRow]) -> None:
        with self._tx() as db:
            db.executemany(
                f"INSERT OR REPLACE INTO samples (trial_id, step, {', '.join(SAMPLE_FIELDS)}) "
                f"VALUES (?, ?, {', '.join('?' * len(SAMPLE_FIELDS))})",
                [(trial_id, first_step + i, *row) for i, row in enumerate(rows)],
            )

    def samples(self, trial_id: int, *, every: int = 1) -> list[SampleRow]:
        """Samples in step order, one in ``every``."""
        rows = self._db().execute(
            f"SELECT {', '.join(SAMPLE_FIELDS)} FROM samples WHERE trial_id = ? AND step % ? = 0 ORDER BY step",
            (trial_id, max(1, every)),
        ).fetchall()
        return [tuple(r) for r in rows]  # type: ignore[misc]

    # -- presets ------------------------------------------------------------------
    def list_presets(self) -> list[PresetPublic]:
        rows = self._db().execute("SELECT name, created_at FROM presets ORDER BY name").fetchall()
        return [PresetPublic(name=r[0], created_at=datetime.fromisoformat(r[1])) for r in rows]

    def get_preset(self, name: str) -> RigParams:
        row = self._db().execute("SELECT params FROM presets WHERE name = ?", (name,)).fetchone()
        if row is None:
            raise NotFoundError(f"preset {name!r} not found")
        return RigParams.model_validate_json(row[0])

    def put_preset(self, name: str, params: RigParams) -> PresetPublic:
        now = utc_now()
        with self._tx() as db:
            db.execute(
                "INSERT INTO presets (name, created_at, params) VALUES (?, ?, ?) "
                "ON CONFLICT(name) DO UPDATE SET params = excluded.params",
                (name, _iso(now), params.model_dump_json()),
            )
            created = db.execute("SELECT created_at FROM presets WHERE name = ?", (name,)).fetchone()[0]
        return PresetPublic(name=name, created_at=datetime.fromisoformat(created))

    def delete_preset(self, name: str) -> None:
        with self._tx() as db:
            if db.execute("DELETE FROM presets WHERE name = ?", (name,)).rowcount == 0:
                raise NotFoundError(f"preset {name!r} not found")

    # -- subjects -----------------------------------------------------------------
    @staticmethod
    def _subject_from_row(row: Sequence[Any]) -> SubjectPublic:
        cal = ArmCalibrationPublic.model_validate_json(row[2]) if row[2] != "null" else None
        return SubjectPublic(id=int(row[0]), name=row[1], calibration=cal)

    def create_subject(self, data: SubjectCreate) -> SubjectPublic:
        try:
            with self._tx() as db:
                cur = db.execute("INSERT INTO subjects (name, arm_params) VALUES (?, 'null')", (data.name,))
        except sqlite3.IntegrityError as exc:
            raise DuplicateError(f"subject {data.name!r} exists") from exc
        return self.get_subject(int(cur.lastrowid or 0))

    def get_subject(self, subject_id: int) -> SubjectPublic:
        row = self._db().execute("SELECT id, name, arm_params FROM subjects WHERE id = ?", (subject_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"subject {subject_id} not found")
        return self._subject_from_row(row)

    def list_subjects(self) -> list[SubjectPublic]:
        rows = self._db().execute("SELECT id, name, arm_params FROM subjects ORDER BY name").fetchall()
        return [self._subject_from_row(r) for r in rows]

    def set_subject_calibration(self, subject_id: int, calibration: ArmCalibrationPublic) -> SubjectPublic:
        with self._tx() as db:
            cur = db.execute("UPDATE subjects SET arm_params = ? WHERE id = ?",
                             (calibration.model_dump_json(), subject_id))
            if cur.rowcount == 0:
                raise NotFoundError(f"subject {subject_id} not found")
        return self.get_subject(subject_id)

    def delete_subject(self, subject_id: int) -> None:
        """Delete the subject and its calibration (its trials keep the arm they recorded)."""
        with self._tx() as db:
            if db.execute("DELETE FROM subjects WHERE id = ?", (subject_id,)).rowcount == 0:
                raise NotFoundError(f"subject {subject_id} not found")


Store = SqliteStore


def open_store(url: str) -> Store:
    """The repository for ``url``; only ``sqlite:///PATH`` today."""
    if url.startswith("sqlite:"):
        return SqliteStore(_sqlite_path(url))
    raise ValueError(f"unsupported database URL {url!r} (supported: sqlite:///PATH)")


class SampleWriter:
    """Batches samples and events from the control thread into the store.

    ``append_sample`` / ``append_event`` only append to a deque; a writer
    thread commits what accumulated every ``flush_every_s``.
    """

    def __init__(self, store: Store, *, flush_every_s: float = 0.01) -> None:
        if not 0 < flush_every_s <= 0.05:
            raise ValueError(f"flush_every_s must be within (0, 0.05] s, got {flush_every_s!r}")
        self._store = store
        self._flush_every_s = flush_every_s
        self._queue: collections.deque[tuple[str, Any]] = collections.deque()
        self._steps: dict[int, int] = {}
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._flushed = threading.Condition()
        self._generation = 0
        self._thread: threading.Thread | None = None
        self.errors = 0

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sample-writer", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Write everything queued, then end the thread."""
        if self._thread is not None:
            self._stop.set()
            self._wake.set()
            self._thread.join(5.0)
            self._thread = None
        self._drain()

    def append_sample(self, trial_id: int, row: SampleRow) -> None:
        """Queue one sample (called from the control thread; O(1), no I/O)."""
        self._queue.append(("s", (trial_id, row)))

    def append_event(self, event: EventCreate) -> None:
        self._queue.append(("e", event))

    def flush(self, timeout_s: float = 2.0) -> None:
        """Block until everything queued before the call is committed."""
        if self._thread is None:
            self._drain()
            return
        with self._flushed:
            target = self._generation + 2  # the batch in progress may predate the call
            self._wake.set()
            self._flushed.wait_for(lambda: self._generation >= target, timeout_s)

    def _drain(self) -> None:
        batch: dict[int, list[SampleRow]] = {}
        events: list[EventCreate] = []
        while self._queue:
            kind, item = self._queue.popleft()
            if kind == "s":
                batch.setdefault(item[0], []).append(item[1])
            else:
                events.append(item)
        try:
            for trial_id, rows in batch.items():
                first = self._steps.get(trial_id, 0)
                self._store.add_samples(trial_id, first, rows)
                self._steps[trial_id] = first + len(rows)
            if events:
                self._store.add_events(events)
        except sqlite3.Error:
            self.errors += 1
            log.exception("sample writer: batch of %d trials lost", len(batch))

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self._flush_every_s)
            self._wake.clear()
            self._drain()
            with self._flushed:
                self._generation += 1
                self._flushed.notify_all()
