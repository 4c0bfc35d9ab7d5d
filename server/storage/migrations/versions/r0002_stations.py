"""Stations: every trial, event and calibration records its station; the calibration history; list columns.

- ``stations``: one row per ``sinusim serve --station NAME``, with its heartbeat.
- ``trials``: ``station``, ``rate_hz``, ``duration_s`` (sortable), ``sample_count`` (kept by the
  sample writer in the transaction that adds the samples, so a listing never counts samples);
  indexes for the trial table; a partial unique index: one running trial per station.
- ``events.station``; ``calibrations`` (one row per calibration, with its station) replaces
  ``subjects.arm_params`` (the latest calibration moves there).

Rows from before this revision get the station ''; the first server to start on the
database adopts them (``Store.adopt_unassigned``).

Revision ID: 0002
Revises: 0001
Create Date: 2026-11-02
"""

from __future__ import annotations

import json
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

from sinusim.server.storage.types import JsonDoc, RowIdType, UtcDateTime

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

_RUNNING = sa.text("state = 'running'")


def upgrade() -> None:
    op.create_table(
        "stations",
        sa.Column("name", sa.Text, primary_key=True),
        sa.Column("url", sa.Text, nullable=False, server_default=""),
        sa.Column("host", sa.Text, nullable=False, server_default=""),
        sa.Column("pid", sa.Integer),
        sa.Column("started_at", UtcDateTime, nullable=False),
        sa.Column("heartbeat_at", UtcDateTime, nullable=False),
        sa.Column("stopped_at", UtcDateTime),
    )
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("station", sa.Text, nullable=False, server_default=""))
        batch.add_column(sa.Column("rate_hz", sa.Float))
        batch.add_column(sa.Column("duration_s", sa.Float))
        batch.add_column(sa.Column("sample_count", sa.Integer, nullable=False, server_default="0"))
    op.execute("UPDATE trials SET sample_count = (SELECT COUNT(*) FROM samples WHERE samples.trial_id = trials.id)")
    conn = op.get_bind()
    trials = sa.table("trials", sa.column("id", RowIdType), sa.column("started_at", UtcDateTime),
                      sa.column("ended_at", UtcDateTime), sa.column("duration_s", sa.Float))
    durations = [
        {"i": row.id, "d": (row.ended_at - row.started_at).total_seconds()}
        for row in conn.execute(sa.select(trials).where(trials.c.started_at.is_not(None),
                                                        trials.c.ended_at.is_not(None)))
    ]
    if durations:
        conn.execute(trials.update().where(trials.c.id == sa.bindparam("i")).values(duration_s=sa.bindparam("d")),
                     durations)
    op.create_index("trials_created_at", "trials", ["created_at"])
    op.create_index("trials_station_created_at", "trials", ["station", "created_at"])
    op.create_index("trials_one_running_per_station", "trials", ["station"], unique=True,
                    sqlite_where=_RUNNING, postgresql_where=_RUNNING)
    with op.batch_alter_table("events") as batch:
        batch.add_column(sa.Column("station", sa.Text, nullable=False, server_default=""))

    subjects = sa.table("subjects", sa.column("id", RowIdType), sa.column("arm_params", JsonDoc))
    latest = [(row.id, row.arm_params) for row in conn.execute(sa.select(subjects)) if row.arm_params is not None]
    with op.batch_alter_table("subjects") as batch:
        batch.drop_column("arm_params")
    calibrations = op.create_table(
        "calibrations",
        sa.Column("id", RowIdType, primary_key=True, autoincrement=True),
        sa.Column("subject_id", RowIdType, sa.ForeignKey("subjects.id", ondelete="CASCADE"), nullable=False),
        sa.Column("station", sa.Text, nullable=False),
        sa.Column("calibrated_at", UtcDateTime, nullable=False),
        sa.Column("record", JsonDoc, nullable=False),
        sqlite_autoincrement=True,
    )
    op.create_index("calibrations_subject", "calibrations", ["subject_id", "id"])
    rows = []
    for subject_id, record in latest:
        doc = json.loads(record) if isinstance(record, str) else record
        rows.append({"subject_id": subject_id, "station": "", "record": doc,
                     "calibrated_at": _parse_time(doc.get("calibrated_at"))})
    if rows:
        op.bulk_insert(calibrations, rows)


def _parse_time(value: object) -> datetime:
    if isinstance(value, str):
        parsed = datetime.fromisoformat(value)
        return parsed if parsed.tzinfo else parsed.replace(tzinfo=UTC)
    return datetime.now(UTC)


def downgrade() -> None:
    raise NotImplementedError("0002 is not reversible: restore a backup (pg_dump or a copy of the SQLite file)")
