"""metric_values: each trial's numeric metrics as rows, for sorting by a metric and the cohort view.

Backfilled from ``trials.metrics`` (numbers as they are, booleans as 0/1).

Revision ID: 0003
Revises: 0002
Create Date: 2026-11-02
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from sinusim.server.storage.types import JsonDoc, RowIdType, UtcDateTime

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    values = op.create_table(
        "metric_values",
        sa.Column("trial_id", RowIdType, sa.ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("key", sa.Text, primary_key=True),
        sa.Column("value", sa.Float, nullable=False),
        sa.Column("subject", sa.Text, nullable=False),
        sa.Column("station", sa.Text, nullable=False),
        sa.Column("state", sa.Text, nullable=False),
        sa.Column("created_at", UtcDateTime, nullable=False),
    )
    op.create_index("metric_values_key_value", "metric_values", ["key", "value"])
    op.create_index("metric_values_cohort", "metric_values", ["key", "state", "subject", "created_at", "value"])
    trials = sa.table("trials", sa.column("id", RowIdType), sa.column("subject", sa.Text),
                      sa.column("station", sa.Text), sa.column("state", sa.Text),
                      sa.column("created_at", UtcDateTime), sa.column("metrics", JsonDoc))
    rows = []
    for t in op.get_bind().execute(sa.select(trials).where(trials.c.metrics.is_not(None))):
        for key, value in (t.metrics or {}).items():
            if isinstance(value, bool | int | float):
                rows.append({"trial_id": t.id, "key": key, "value": float(value), "subject": t.subject,
                             "station": t.station, "state": t.state, "created_at": t.created_at})
    for k in range(0, len(rows), 5000):
        op.bulk_insert(values, rows[k:k + 5000])


def downgrade() -> None:
    op.drop_table("metric_values")
