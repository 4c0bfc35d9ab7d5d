"""trial_scores: one narrow row per completed trial with trainee metrics, for proficiency; store_counters.

- ``trial_scores``: a trial's subject, creation time, trainee status, RMSD and judged trainee
  metrics, stamped with ``version`` (docs/ARCHITECTURE.md, "Scores"). Backfilled from
  ``trials.metrics`` (a trial whose metrics no longer validate gets no row: a listing skips it too).
- ``store_counters``: ``trial_scores`` counts the writes to that table (the backfill's rows are 1..N).
- Drops ``metric_values_cohort`` (made by 0003 for an SQL cohort aggregate that nothing serves).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16
"""

from __future__ import annotations

import logging
from datetime import UTC, datetime, timedelta
from typing import Any

import sqlalchemy as sa
from alembic import op
from pydantic import ValidationError

from sinusim.controller.assessment.proficiency import METRIC_KEYS
from sinusim.server.schemas import TrialMetrics
from sinusim.server.storage.types import JsonDoc, RowIdType, UtcDateTime

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

log = logging.getLogger("sinusim.server.storage")
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def upgrade() -> None:
    scores = op.create_table(
        "trial_scores",
        sa.Column("trial_id", RowIdType, sa.ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("version", sa.BigInteger, nullable=False),
        sa.Column("subject", sa.Text, nullable=False),
        sa.Column("created_us", sa.BigInteger, nullable=False),
        sa.Column("status", sa.Text, nullable=False),
        sa.Column("rmsd_percent", sa.Float),
        *(sa.Column(key, sa.Float) for key in METRIC_KEYS),
    )
    op.create_index("trial_scores_version", "trial_scores", ["version"])
    counters = op.create_table(
        "store_counters",
        sa.Column("name", sa.Text, primary_key=True),
        sa.Column("n", sa.BigInteger, nullable=False),
    )
    op.drop_index("metric_values_cohort", table_name="metric_values")
    # The backfill, as ``storage.scores.score_columns`` makes a row (this revision's copy: a revision keeps its meaning).
    trials = sa.table("trials", sa.column("id", RowIdType), sa.column("subject", sa.Text),
                      sa.column("state", sa.Text), sa.column("created_at", UtcDateTime),
                      sa.column("metrics", JsonDoc))
    rows: list[dict[str, Any]] = []
    for t in op.get_bind().execute(sa.select(trials).where(trials.c.state == "completed", trials.c.metrics.is_not(None))
                                   .order_by(trials.c.created_at, trials.c.id)):
        try:
            metrics = TrialMetrics.model_validate(t.metrics)
        except ValidationError:
            log.warning("trial %s: its metrics do not validate; no score row", t.id)
            continue
        if metrics.trainee is not None:
            rows.append({"trial_id": t.id, "version": len(rows) + 1, "subject": t.subject,
                         "created_us": (t.created_at - _EPOCH) // timedelta(microseconds=1),
                         "status": metrics.trainee.status, "rmsd_percent": metrics.rmsd_percent,
                         **{key: getattr(metrics.trainee, key) for key in METRIC_KEYS}})
    for k in range(0, len(rows), 2000):
        op.bulk_insert(scores, rows[k:k + 2000])
    op.bulk_insert(counters, [{"name": "trial_scores", "n": len(rows)}])


def downgrade() -> None:
    raise NotImplementedError("revisions do not downgrade: restore a backup")
