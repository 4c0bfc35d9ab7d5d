"""The tables at the newest migration (SQLAlchemy Core), for the queries of the repository.

The schema itself is made by the Alembic revisions in ``migrations/versions``;
this module describes what they produce, and ``tests/server/test_storage_migrations.py``
checks that the two agree. Adding a table: declare it here, write a revision
on top of the head (docs/ARCHITECTURE.md, "Adding a table").
"""

from __future__ import annotations

from sqlalchemy import BigInteger, Column, Float, ForeignKey, Index, Integer, MetaData, Table, Text, text

from sinusim.controller.assessment.proficiency import METRIC_KEYS
from sinusim.server.schemas import SAMPLE_FIELDS
from sinusim.server.storage.types import JsonDoc, RowIdType, UtcDateTime

metadata = MetaData()

trials = Table(
    "trials", metadata,
    Column("id", RowIdType, primary_key=True, autoincrement=True),
    Column("subject", Text, nullable=False),
    Column("condition", Text, nullable=False),
    Column("notes", Text, nullable=False),
    Column("state", Text, nullable=False),
    Column("created_at", UtcDateTime, nullable=False),
    Column("started_at", UtcDateTime),
    Column("ended_at", UtcDateTime),
    Column("params", JsonDoc, nullable=False),
    Column("metrics", JsonDoc),
    Column("station", Text, nullable=False, server_default=""),
    Column("rate_hz", Float),
    Column("duration_s", Float),
    Column("sample_count", Integer, nullable=False, server_default="0"),
    Index("trials_subject", "subject"),
    Index("trials_state", "state"),
    Index("trials_created_at", "created_at"),
    Index("trials_station_created_at", "station", "created_at"),
    # The database, not the process, keeps a station to one running trial.
    Index("trials_one_running_per_station", "station", unique=True,
          sqlite_where=text("state = 'running'"), postgresql_where=text("state = 'running'")),
    sqlite_autoincrement=True,
)

events = Table(
    "events", metadata,
    Column("id", RowIdType, primary_key=True, autoincrement=True),
    Column("trial_id", RowIdType, ForeignKey("trials.id", ondelete="CASCADE"), nullable=False),
    Column("t", Float, nullable=False),
    Column("kind", Text, nullable=False),
    Column("detail", Text, nullable=False),
    Column("station", Text, nullable=False, server_default=""),
    Index("events_trial", "trial_id"),
    sqlite_autoincrement=True,
)

# Each numeric (or boolean, as 0/1) metric of a trial as a row, with the trial's fields the listings filter
# on: sorting 10,000 trials by a metric reads this narrow table instead of parsing every trial's metrics JSON.
# Kept by the repository in the transaction that sets the metrics.
metric_values = Table(
    "metric_values", metadata,
    Column("trial_id", RowIdType, ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True),
    Column("key", Text, primary_key=True),
    Column("value", Float, nullable=False),
    Column("subject", Text, nullable=False),
    Column("station", Text, nullable=False),
    Column("state", Text, nullable=False),
    Column("created_at", UtcDateTime, nullable=False),
    Index("metric_values_key_value", "key", "value"),
)

# What proficiency reads of a completed trial with trainee metrics, one narrow row each (no JSON), so a server
# reads 10,000 of them at its start in milliseconds and then only what changed (docs/ARCHITECTURE.md, "Scores").
# Kept by the repository in the transaction that completes, changes or deletes the trial, which also bumps
# ``store_counters['trial_scores']`` and stamps the row with the new count (``version``).
trial_scores = Table(
    "trial_scores", metadata,
    Column("trial_id", RowIdType, ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True),
    Column("version", BigInteger, nullable=False),
    Column("subject", Text, nullable=False),
    # The trial's creation time in microseconds since 1970 UTC: an integer reads 10x faster than a time.
    Column("created_us", BigInteger, nullable=False),
    Column("status", Text, nullable=False),
    Column("rmsd_percent", Float),
    *(Column(key, Float) for key in METRIC_KEYS),
    Index("trial_scores_version", "version"),
)

# Named counters bumped by writers in their transaction (a row lock: concurrent writers take turns, so the
# numbers are handed out in commit order); a reader compares one number to know whether anything changed.
store_counters = Table(
    "store_counters", metadata,
    Column("name", Text, primary_key=True),
    Column("n", BigInteger, nullable=False),
)

_SAMPLE_TYPES = {"region": Integer, "phase": Text, "status": Text}

samples = Table(
    "samples", metadata,
    Column("trial_id", RowIdType, ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True),
    Column("step", Integer, primary_key=True),
    *(Column(name, _SAMPLE_TYPES.get(name, Float), nullable=name != "t") for name in SAMPLE_FIELDS),
    sqlite_with_rowid=False,
)

presets = Table(
    "presets", metadata,
    Column("name", Text, primary_key=True),
    Column("created_at", UtcDateTime, nullable=False),
    Column("params", JsonDoc, nullable=False),
)

subjects = Table(
    "subjects", metadata,
    Column("id", RowIdType, primary_key=True, autoincrement=True),
    Column("name", Text, nullable=False, unique=True),
    sqlite_autoincrement=True,
)

calibrations = Table(
    "calibrations", metadata,
    Column("id", RowIdType, primary_key=True, autoincrement=True),
    Column("subject_id", RowIdType, ForeignKey("subjects.id", ondelete="CASCADE"), nullable=False),
    Column("station", Text, nullable=False),
    Column("calibrated_at", UtcDateTime, nullable=False),
    Column("record", JsonDoc, nullable=False),
    Index("calibrations_subject", "subject_id", "id"),
    sqlite_autoincrement=True,
)

stations = Table(
    "stations", metadata,
    Column("name", Text, primary_key=True),
    Column("url", Text, nullable=False, server_default=""),
    Column("host", Text, nullable=False, server_default=""),
    Column("pid", Integer),
    Column("started_at", UtcDateTime, nullable=False),
    Column("heartbeat_at", UtcDateTime, nullable=False),
    Column("stopped_at", UtcDateTime),
)

# Proficiency (docs/ASSESSMENT.md): shared by every station of the store, so without a station column.
assessment_experts = Table(
    "assessment_experts", metadata,
    Column("subject_id", RowIdType, ForeignKey("subjects.id", ondelete="CASCADE"), primary_key=True),
    Column("marked_at", UtcDateTime, nullable=False),
)

assessment_settings = Table(
    "assessment_settings", metadata,
    Column("name", Text, primary_key=True),
    Column("doc", JsonDoc, nullable=False),
    Column("updated_at", UtcDateTime, nullable=False),
)
