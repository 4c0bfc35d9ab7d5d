"""Trials, their events and samples: the repository methods over :class:`StoreBase`.

Every write reads back what it wrote, inside its transaction, and
validates it as the API would read it; a record that does not validate is
refused (:class:`RecordError`) and the transaction rolled back, leaving
nothing. A stored row that no longer validates (a schema change, a row
written by an older version) is skipped in listings, its id reported, and
is a RecordError when read alone, never a failure of the whole list.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any, Literal, get_args

from pydantic import TypeAdapter, ValidationError
from sqlalchemy import ColumnElement, Connection, Row, Select, and_, func, insert, select, true, update
from sqlalchemy import exc as sa_exc

from sinusim.controller.assessment.proficiency import METRIC_KEYS
from sinusim.controller.params import RigParams
from sinusim.server.schemas import (
    SAMPLE_FIELDS,
    EventCreate,
    EventPublic,
    SampleRow,
    TrialCreate,
    TrialMetrics,
    TrialPublic,
)
from sinusim.server.storage.base import StoreBase, utc_now, valid_id, validated
from sinusim.server.storage.errors import NotFoundError, RecordError, RunConflictError
from sinusim.server.storage.scores import drop_score, sync_score
from sinusim.server.storage.tables import calibrations, events, metric_values, samples, trials

log = logging.getLogger("sinusim.server.storage")

RESTART_EVENT = "server restarted while running"
_SAMPLE_ROWS: TypeAdapter[list[SampleRow]] = TypeAdapter(list[SampleRow])
_SAMPLE_COLS = [samples.c[name] for name in SAMPLE_FIELDS]

# -- sorting -----------------------------------------------------------------------------
_COLUMN_SORTS: dict[str, ColumnElement[Any]] = {
    "created_at": trials.c.created_at, "id": trials.c.id, "subject": trials.c.subject, "state": trials.c.state,
    "station": trials.c.station, "condition": trials.c.condition, "duration": trials.c.duration_s,
    "sample_count": trials.c.sample_count,
}


_NOT_NULL_SORTS = frozenset(name for name, col in _COLUMN_SORTS.items() if not getattr(col, "nullable", True))


def _metric_kind(annotation: Any) -> str | None:
    """'number' (int, float or bool: a metric_values row), 'text', or None (not sortable)."""
    kinds = {a for a in (get_args(annotation) or (annotation,)) if a is not type(None)}
    if kinds and kinds <= {int, float, bool}:
        return "number"
    return "text" if kinds == {str} else None


_METRIC_KINDS = {name: kind for name, info in TrialMetrics.model_fields.items()
                 if name not in _COLUMN_SORTS and (kind := _metric_kind(info.annotation)) is not None}
#: ``trainee_<key>``: the judged trainee metrics (what the score card shows), read from the metrics JSON.
#: The rig's ``plunge_depth_mm`` (the first PLUNGE_WINDOW_S after the fracture) is not the trainee's (the whole
#: rest of the trial), so a table that shows the trainee's figure must sort by it.
_TRAINEE_SORTS = {f"trainee_{key}": key for key in METRIC_KEYS}
#: What ``GET /api/trials?sort=`` accepts: trial columns, every metric key and every trainee metric.
TRIAL_SORT_KEYS: tuple[str, ...] = (*_COLUMN_SORTS, *_METRIC_KINDS, *_TRAINEE_SORTS)


def metric_value_rows(trial: Row[Any]) -> list[dict[str, Any]]:
    """The ``metric_values`` rows of a trial row: each numeric or boolean metric (booleans as 0/1)."""
    return [{"trial_id": trial.id, "key": key, "value": float(value), "subject": trial.subject,
             "station": trial.station, "state": trial.state, "created_at": trial.created_at}
            for key, value in (trial.metrics or {}).items() if isinstance(value, bool | int | float)]


@dataclass(frozen=True)
class TrialPage:
    """One page of a trial listing: the trials, how many match, and the matching ids that no longer validate."""

    items: list[TrialPublic]
    total: int
    unreadable: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class TrialSummary:
    """A trial without its params and events: what learning curves and the cohort view aggregate."""

    id: int
    subject: str
    station: str
    state: str
    created_at: datetime
    duration_s: float | None
    sample_count: int
    metrics: TrialMetrics | None


def _trial_public(row: Row[Any], trial_events: list[EventPublic]) -> TrialPublic:
    return validated(TrialPublic, {
        "id": row.id, "subject": row.subject, "condition": row.condition, "notes": row.notes, "state": row.state,
        "created_at": row.created_at, "started_at": row.started_at, "ended_at": row.ended_at,
        "params": row.params, "metrics": row.metrics, "events": trial_events, "sample_count": row.sample_count,
        "station": row.station, "rate_hz": row.rate_hz, "duration_s": row.duration_s,
    }, f"trial {row.id}")


def _event_public(row: Row[Any]) -> EventPublic:
    return validated(EventPublic, {"t": row._mapping["t"], "kind": row.kind, "detail": row.detail}, f"event {row.id}")


def _run(conn: Connection, ordered: Callable[[bool], Select[Any]], size: int, offset: int, limit: int) -> list[int]:
    """The ids at ``offset`` .. ``offset + limit`` of a run of ``size`` rows; ``ordered(reverse)`` selects the run.

    Sorts ids alone (then the caller reads the page's rows: sorting whole rows, params included, cost 3x
    more). A page in the back half is read from the other end, the order reversed: an offset costs a
    scan of the rows it skips, so the last page of 10,000 cost 5x the first.
    """
    if limit <= 0 or offset >= size:
        return []
    if offset + limit // 2 <= size // 2:
        return list(conn.execute(ordered(False).offset(offset).limit(limit)).scalars())
    count = min(limit, size - offset)
    return list(conn.execute(ordered(True).offset(size - offset - count).limit(count)).scalars())[::-1]


class TrialsRepo(StoreBase):
    """Trials, events and samples."""

    # -- reading ---------------------------------------------------------------------------
    def _events_of(self, conn: Connection, trial_ids: Sequence[int]) -> dict[int, list[EventPublic]]:
        out: dict[int, list[EventPublic]] = {i: [] for i in trial_ids}
        if trial_ids:
            which = events.c.trial_id == trial_ids[0] if len(trial_ids) == 1 else events.c.trial_id.in_(trial_ids)
            rows = conn.execute(select(events).where(which).order_by(events.c.trial_id, events.c.t, events.c.id))
            for row in rows:
                if row.trial_id in out:
                    out[row.trial_id].append(_event_public(row))
        return out

    def _get_trial(self, conn: Connection, trial_id: int) -> TrialPublic:
        row = conn.execute(select(trials).where(trials.c.id == trial_id)).first() if valid_id(trial_id) else None
        if row is None:
            raise NotFoundError(f"trial {trial_id} not found")
        return _trial_public(row, self._events_of(conn, [trial_id])[trial_id])

    def get_trial(self, trial_id: int) -> TrialPublic:
        """The trial with its events; NotFoundError, or RecordError if it no longer validates."""
        with self._read() as conn:
            return self._get_trial(conn, trial_id)

    @staticmethod
    def _filters(table: Any = trials, *, subject: str | None, state: str | None, station: str | None,
                 since: datetime | None, until: datetime | None,
                 subject_contains: str | None = None) -> list[ColumnElement[bool]]:
        """The filters on ``table``: ``trials``, or ``metric_values``, which carries the same columns."""
        where: list[ColumnElement[bool]] = []
        for column, value in ((table.c.subject, subject), (table.c.state, state), (table.c.station, station)):
            if value is not None:
                where.append(column == value)
        if subject_contains:  # a search box: any part of the name, case-insensitive (ASCII case on SQLite)
            where.append(func.lower(table.c.subject).contains(subject_contains.lower(), autoescape=True))
        if since is not None:
            where.append(table.c.created_at >= since)
        if until is not None:
            where.append(table.c.created_at < until)
        return where

    def list_trials(
        self, *, subject: str | None = None, state: str | None = None, station: str | None = None,
        since: datetime | None = None, until: datetime | None = None, sort: str = "created_at",
        order: Literal["asc", "desc"] = "desc", offset: int = 0, limit: int = 50, subject_contains: str | None = None,
    ) -> TrialPage:
        """A page of the trials of every station matching the filters, sorted (nulls last, then by id).

        ``subject`` matches the name exactly, ``subject_contains`` any part of it, ignoring case.
        """
        if sort not in TRIAL_SORT_KEYS:
            raise ValueError(f"sort must be one of {', '.join(TRIAL_SORT_KEYS)}, got {sort!r}")
        if order not in ("asc", "desc"):
            raise ValueError(f"order must be asc or desc, got {order!r}")
        filters = {"subject": subject, "state": state, "station": station, "since": since, "until": until,
                   "subject_contains": subject_contains}
        where = and_(true(), *self._filters(**filters))

        def direction(column: ColumnElement[Any], reverse: bool) -> ColumnElement[Any]:
            return column.asc() if (order == "asc") != reverse else column.desc()

        def nulls_last(column: ColumnElement[Any], reverse: bool) -> ColumnElement[Any]:
            return direction(column, reverse).nulls_first() if reverse else direction(column, reverse).nulls_last()

        with self._read() as conn:
            total = int(conn.execute(select(func.count()).select_from(trials).where(where)).scalar_one())
            if sort in _METRIC_KINDS and _METRIC_KINDS[sort] == "number":
                # Two runs: the trials with the value, from the narrow table alone (its index walked in order,
                # filtered on its own copies of the trials' columns), then those without it, by id.
                v = metric_values
                has = and_(v.c.key == sort, *self._filters(v, **filters))
                valued = int(conn.execute(select(func.count()).select_from(v).where(has)).scalar_one())
                lacking = and_(where, ~select(v.c.trial_id).where(v.c.trial_id == trials.c.id,
                                                                  v.c.key == sort).exists())
                ids = _run(conn, lambda rev: select(v.c.trial_id).where(has).order_by(
                    direction(v.c.value, rev), direction(v.c.trial_id, rev)), valued, offset, limit)
                ids += _run(conn, lambda rev: select(trials.c.id).where(lacking).order_by(direction(trials.c.id, rev)),
                            total - valued, max(0, offset - valued), limit - len(ids))
            else:
                if sort in _COLUMN_SORTS:
                    key = _COLUMN_SORTS[sort]
                elif sort in _TRAINEE_SORTS:
                    key = trials.c.metrics[("trainee", _TRAINEE_SORTS[sort])].as_float()
                else:
                    key = trials.c.metrics[sort].as_string()
                # NULLS LAST only where a value can be missing: on a NOT NULL column it would keep PostgreSQL off
                # the index.
                first = direction if sort in _NOT_NULL_SORTS else nulls_last
                ids = _run(conn, lambda rev: select(trials.c.id).where(where).order_by(
                    first(key, rev), *([direction(trials.c.id, rev)] if sort != "id" else [])), total, offset, limit)
            by_id = {r.id: r for r in conn.execute(select(trials).where(trials.c.id.in_(ids)))} if ids else {}
            rows = [by_id[i] for i in ids if i in by_id]
            trial_events = self._events_of(conn, ids)
        items, unreadable = [], []
        for row in rows:
            try:
                items.append(_trial_public(row, trial_events[row.id]))
            except RecordError as exc:
                unreadable.append(int(row.id))
                log.warning("skipped in a listing: %s", exc)
        return TrialPage(items, total, unreadable)

    def trial_summaries(self, *, subject: str | None = None, station: str | None = None,
                        state: str | None = None) -> tuple[list[TrialSummary], list[int]]:
        """Every matching trial, oldest first, without params and events; and the ids whose metrics do not validate."""
        where = and_(true(), *self._filters(subject=subject, state=state, station=station, since=None, until=None))
        cols = [trials.c.id, trials.c.subject, trials.c.station, trials.c.state, trials.c.created_at,
                trials.c.duration_s, trials.c.sample_count, trials.c.metrics]
        with self._read() as conn:
            rows = conn.execute(select(*cols).where(where).order_by(trials.c.created_at, trials.c.id)).all()
        out, unreadable = [], []
        for r in rows:
            try:
                metrics = validated(TrialMetrics, r.metrics, f"trial {r.id} metrics") if r.metrics else None
            except RecordError as exc:
                unreadable.append(int(r.id))
                log.warning("skipped in a summary: %s", exc)
                continue
            out.append(TrialSummary(r.id, r.subject, r.station, r.state, r.created_at, r.duration_s,
                                    r.sample_count, metrics))
        return out, unreadable

    def running_trial_id(self, station: str | None = None) -> int | None:
        """The trial running on ``station`` (default: this one)."""
        with self._read() as conn:
            return conn.execute(select(trials.c.id).where(
                trials.c.state == "running", trials.c.station == (station or self.station))).scalar()

    def events(self, trial_id: int) -> list[EventPublic]:
        with self._read() as conn:
            return self._events_of(conn, [trial_id])[trial_id] if valid_id(trial_id) else []

    def samples(self, trial_id: int, *, every: int = 1) -> list[SampleRow]:
        """Samples in step order, one in ``every``."""
        if not valid_id(trial_id):
            return []
        query = select(*_SAMPLE_COLS).where(samples.c.trial_id == trial_id)
        if every > 1:
            query = query.where(samples.c.step % every == 0)
        with self._read() as conn:
            return [tuple(r) for r in conn.execute(query.order_by(samples.c.step))]  # type: ignore[misc]

    def iter_samples(self, trial_id: int, *, batch: int = 10_000) -> Iterator[list[SampleRow]]:
        """The samples in step order, ``batch`` rows at a time, each batch its own short read (for streaming)."""
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        last = -1
        while valid_id(trial_id):
            with self._read() as conn:
                rows = conn.execute(select(samples.c.step, *_SAMPLE_COLS)
                                    .where(samples.c.trial_id == trial_id, samples.c.step > last)
                                    .order_by(samples.c.step).limit(batch)).all()
            if not rows:
                return
            last = rows[-1][0]
            yield [tuple(r[1:]) for r in rows]  # type: ignore[misc]

    # -- writing ---------------------------------------------------------------------------
    def create_trial(self, data: TrialCreate, params: RigParams) -> TrialPublic:
        """A pending trial of this station with ``params``; RecordError (nothing written) if it would not validate."""
        with self._write() as conn:
            trial_id = conn.execute(insert(trials).values(
                subject=data.subject, condition=data.condition, notes=data.notes, state="pending",
                created_at=utc_now(), params=params.model_dump(mode="json"), station=self.station,
                sample_count=0).returning(trials.c.id)).scalar_one()
            return self._get_trial(conn, trial_id)

    def claim_trial(self, trial_id: int) -> None:
        """Mark a pending trial running on this station, atomically in the database.

        RunConflictError if it is not pending (another station may have claimed it) or this
        station already runs one (the partial unique index); NotFoundError if it does not exist.
        """
        try:
            with self._write() as conn:
                claimed = conn.execute(update(trials).where(trials.c.id == trial_id, trials.c.state == "pending")
                                       .values(state="running", station=self.station)).rowcount if valid_id(trial_id) else 0
                if not claimed:
                    state = conn.execute(select(trials.c.state, trials.c.station)
                                         .where(trials.c.id == trial_id)).first() if valid_id(trial_id) else None
                    if state is None:
                        raise NotFoundError(f"trial {trial_id} not found")
                    where = f" on station {state.station}" if state.state == "running" else ""
                    raise RunConflictError(f"trial {trial_id} is {state.state}{where}; only a pending trial can start")
        except sa_exc.IntegrityError as exc:
            running = self.running_trial_id()
            raise RunConflictError(f"station {self.station} already runs trial {running}") from exc

    def set_trial_state(
        self, trial_id: int, state: str, *, started_at: datetime | None = None, ended_at: datetime | None = None,
        metrics: TrialMetrics | None = None, params: RigParams | None = None, rate_hz: float | None = None,
    ) -> TrialPublic:
        """Update a trial; the duration follows from its start and end. Validated before commit."""
        values: dict[str, Any] = {"state": state}
        for name, value in (("started_at", started_at), ("ended_at", ended_at), ("rate_hz", rate_hz)):
            if value is not None:
                values[name] = value
        if metrics is not None:
            values["metrics"] = metrics.model_dump(mode="json")
        if params is not None:
            values["params"] = params.model_dump(mode="json")
        try:
            with self._write() as conn:
                if not valid_id(trial_id) or conn.execute(
                        update(trials).where(trials.c.id == trial_id).values(**values)).rowcount == 0:
                    raise NotFoundError(f"trial {trial_id} not found")
                row = conn.execute(select(trials).where(trials.c.id == trial_id)).one()
                if row.started_at is not None and row.ended_at is not None:
                    conn.execute(update(trials).where(trials.c.id == trial_id).values(
                        duration_s=(row.ended_at - row.started_at).total_seconds()))
                if metrics is not None:
                    conn.execute(metric_values.delete().where(metric_values.c.trial_id == trial_id))
                    if rows := metric_value_rows(row):
                        conn.execute(insert(metric_values), rows)
                else:
                    conn.execute(update(metric_values).where(metric_values.c.trial_id == trial_id).values(state=state))
                sync_score(conn, trial_id)
                return self._get_trial(conn, trial_id)
        except sa_exc.IntegrityError as exc:
            raise RunConflictError(f"station {self.station} already runs a trial") from exc

    def delete_trial(self, trial_id: int) -> None:
        """Delete a trial with its events and samples; RunConflictError while it runs (on any station)."""
        with self._write() as conn:
            if valid_id(trial_id):
                found = conn.execute(select(trials.c.state, trials.c.station).where(trials.c.id == trial_id)
                                     .with_for_update()).first()
                if found is not None and found.state == "running":
                    raise RunConflictError(
                        f"trial {trial_id} is running; stop it first" if found.station == self.station
                        else self._running_elsewhere(conn, trial_id, found.station))
                drop_score(conn, trial_id)
            if not valid_id(trial_id) or conn.execute(trials.delete().where(trials.c.id == trial_id)).rowcount == 0:
                raise NotFoundError(f"trial {trial_id} not found")

    def recover_running(self) -> list[int]:
        """Mark this station's trials left ``running`` by a dead server ``aborted`` (samples kept); their ids.

        Call it only once this server holds the station (``claim_station``): the trials of a live server are
        its own. A trial ends where its record does, at its last stored sample (``started_at`` + its ``t``;
        ``started_at`` without samples), not at the restart: the downtime is not part of its duration.
        """
        now = utc_now()
        with self._write() as conn:
            rows = conn.execute(select(trials.c.id, trials.c.started_at).where(
                trials.c.state == "running", trials.c.station == self.station)).all()
            for trial_id, started_at in rows:
                last = conn.execute(select(func.max(samples.c.t)).where(samples.c.trial_id == trial_id)).scalar()
                last_s = max(float(last or 0.0), 0.0)
                ended_at = started_at + timedelta(seconds=last_s) if started_at is not None else now
                conn.execute(update(metric_values).where(metric_values.c.trial_id == trial_id).values(state="aborted"))
                conn.execute(update(trials).where(trials.c.id == trial_id).values(
                    state="aborted", ended_at=ended_at, duration_s=last_s if started_at is not None else None))
                conn.execute(insert(events).values(trial_id=trial_id, t=float(last or 0.0), kind="aborted",
                                                   detail=RESTART_EVENT, station=self.station))
        return [int(r[0]) for r in rows]

    def add_events(self, new: Sequence[EventCreate]) -> None:
        self.add_batch({}, new)

    def add_samples(self, trial_id: int, first_step: int, rows: Sequence[SampleRow]) -> None:
        self.add_batch({trial_id: (first_step, rows)}, [])

    def add_batch(self, new_samples: Mapping[int, tuple[int, Sequence[SampleRow]]],
                  new_events: Sequence[EventCreate]) -> None:
        """Samples (``trial_id -> (first step, rows)``) and events in one transaction, validated first.

        Each trial's ``sample_count`` grows in the same transaction, so it always equals its rows.
        """
        sample_rows, counts = [], {}
        for trial_id, (first, rows) in new_samples.items():
            try:
                checked = _SAMPLE_ROWS.validate_python(list(rows))
            except ValidationError as exc:
                raise RecordError(f"samples of trial {trial_id} do not validate: {exc.errors()[0]['msg']}") from None
            sample_rows += [{"trial_id": trial_id, "step": first + i, **dict(zip(SAMPLE_FIELDS, r))}
                            for i, r in enumerate(checked)]
            counts[trial_id] = len(checked)
        event_rows = [{**validated(EventCreate, e.model_dump(), "event").model_dump(), "station": self.station}
                      for e in new_events]
        if not sample_rows and not event_rows:
            return
        with self._write() as conn:
            if sample_rows:
                conn.execute(insert(samples), sample_rows)
                for trial_id, n in counts.items():
                    conn.execute(update(trials).where(trials.c.id == trial_id)
                                 .values(sample_count=trials.c.sample_count + n))
            if event_rows:
                conn.execute(insert(events), event_rows)

    def adopt_unassigned(self) -> int:
        """Give this station the trials, events and calibrations of a database from before stations; how many trials."""
        with self._write() as conn:
            n = conn.execute(update(trials).where(trials.c.station == "").values(station=self.station)).rowcount
            for table in (events, calibrations, metric_values):  # metric_values: a listing filters on its copy
                conn.execute(update(table).where(table.c.station == "").values(station=self.station))
        return int(n)
