"""Scores: what proficiency reads of each completed trial with trainee metrics, one narrow row per trial.

``trial_scores`` holds, per such trial, its subject, creation time, trainee status, RMSD and the
judged trainee metrics (``METRIC_KEYS``): the same values as the trial's ``metrics`` JSON, so the
cohort view reads numbers instead of parsing and validating 10,000 documents. Every write that
completes, changes or deletes a trial keeps the row in its own transaction (:func:`sync_score`,
:func:`drop_score`) and bumps ``store_counters['trial_scores']``, stamping the row with the new
number; a reader (``sinusim.server.scores.TrialScores``) compares that one number to its own and
reads only the rows stamped after it. The counter's row lock makes concurrent writers take turns,
so the numbers follow the commit order and no row is ever stamped below one already seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any, NamedTuple

from sqlalchemy import Connection, func, insert, select, update

from sinusim.controller.assessment.proficiency import METRIC_KEYS
from sinusim.server.schemas import TrialMetrics
from sinusim.server.storage.base import StoreBase, validated
from sinusim.server.storage.tables import store_counters, trial_scores, trials

#: The ``store_counters`` row of ``trial_scores``.
SCORES_COUNTER = "trial_scores"
EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
_US = timedelta(microseconds=1)
_VALUE_COLS = [trial_scores.c[key] for key in METRIC_KEYS]
_HEAD = [trial_scores.c.trial_id, trial_scores.c.version, trial_scores.c.subject, trial_scores.c.created_us,
         trial_scores.c.status, trial_scores.c.rmsd_percent]


class ScoreRow(NamedTuple):
    """One completed trial with trainee metrics as proficiency sees it: its ``trial_scores`` row, flat.

    A flat named tuple: 10,000 are made at a server's start, and each object more per row (a frozen
    dataclass, a nested tuple of values) cost time there and in the garbage collector.
    """

    trial_id: int
    version: int
    subject: str
    created_us: int  # the trial's creation time, microseconds since 1970 UTC
    status: str
    rmsd_percent: float | None
    # The judged metrics, in METRIC_KEYS order (checked below).
    plunge_depth_mm: float | None
    reaction_time_s: float | None
    overshoot_n: float | None
    peak_force_n: float | None
    fracture_force_n: float | None
    indentation_rate_mm_s: float | None
    indentation_rate_cv: float | None
    time_in_contact_s: float | None
    time_to_fracture_s: float | None

    @property
    def values(self) -> tuple[float | None, ...]:
        """The judged metrics in ``METRIC_KEYS`` order."""
        return self[_FIRST_VALUE:]  # type: ignore[return-value]

    @property
    def created_at(self) -> datetime:
        return EPOCH + timedelta(microseconds=self.created_us)


_FIRST_VALUE = ScoreRow._fields.index("rmsd_percent") + 1
if ScoreRow._fields[_FIRST_VALUE:] != METRIC_KEYS:
    raise RuntimeError(f"ScoreRow's metric fields {ScoreRow._fields[_FIRST_VALUE:]} differ from {METRIC_KEYS}")


@dataclass(frozen=True)
class ScoreChanges:
    """The counter now, the rows stamped after the reader's number (up to the counter), and how many rows exist."""

    version: int
    rows: list[ScoreRow]
    count: int


def score_columns(trial: Any) -> dict[str, Any] | None:
    """The ``trial_scores`` columns of a trial row (id, subject, created_at, state, metrics); None: it has none.

    RecordError if its metrics do not validate (the write that stored them is refused).
    """
    if trial.state != "completed" or not trial.metrics:
        return None
    metrics = validated(TrialMetrics, trial.metrics, f"trial {trial.id} metrics")
    trainee = metrics.trainee
    if trainee is None:  # ran before trainee metrics existed: nothing to judge
        return None
    return {"trial_id": trial.id, "subject": trial.subject, "created_us": (trial.created_at - EPOCH) // _US,
            "status": trainee.status, "rmsd_percent": metrics.rmsd_percent,
            **{key: getattr(trainee, key) for key in METRIC_KEYS}}


def _bump(conn: Connection) -> int:
    return int(conn.execute(update(store_counters).where(store_counters.c.name == SCORES_COUNTER)
                            .values(n=store_counters.c.n + 1).returning(store_counters.c.n)).scalar_one())


def drop_score(conn: Connection, trial_id: int) -> None:
    """Remove a trial's score row (before the trial itself is deleted: the cascade would not bump the counter)."""
    if conn.execute(trial_scores.delete().where(trial_scores.c.trial_id == trial_id)).rowcount:
        _bump(conn)


def sync_score(conn: Connection, trial_id: int) -> None:
    """Make the trial's score row match the trial as stored now, inside the caller's transaction."""
    trial = conn.execute(select(trials.c.id, trials.c.subject, trials.c.created_at, trials.c.state,
                                trials.c.metrics).where(trials.c.id == trial_id)).first()
    wanted = score_columns(trial) if trial is not None else None
    if wanted is None:
        drop_score(conn, trial_id)
        return
    conn.execute(trial_scores.delete().where(trial_scores.c.trial_id == trial_id))
    conn.execute(insert(trial_scores).values(**wanted, version=_bump(conn)))


class ScoresRepo(StoreBase):
    """Reading ``trial_scores``: what changed since a reader's number, and which trials have a row."""

    def score_changes(self, since: int) -> ScoreChanges | None:
        """The rows stamped after ``since`` (a number of the counter); None while the counter still equals it."""
        with self._read() as conn:
            version = int(conn.execute(select(store_counters.c.n).where(
                store_counters.c.name == SCORES_COUNTER)).scalar_one())
            if version == since:
                return None
            # Only up to the counter read above: a row committed meanwhile is read next time, with its number.
            # Fetched at once and made straight from each row: a fetch per row, or a Row's attributes by name,
            # cost 3 us each.
            rows = [ScoreRow._make(r) for r in conn.execute(select(*_HEAD, *_VALUE_COLS).where(
                trial_scores.c.version > since, trial_scores.c.version <= version)).all()]
            count = int(conn.execute(select(func.count()).select_from(trial_scores)).scalar_one())
        return ScoreChanges(version, rows, count)

    def score_trial_ids(self) -> set[int]:
        """The trials that have a score row (a reader's check for deleted ones)."""
        with self._read() as conn:
            return {int(i) for i in conn.execute(select(trial_scores.c.trial_id)).scalars()}
