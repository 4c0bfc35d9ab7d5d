"""Proficiency: which subjects are experts, and the proficiency rules (docs/ASSESSMENT.md).

- ``assessment_experts``: one row per expert subject (deleted with the subject).
- ``assessment_settings``: named JSON documents; ``rules`` holds the ``ProficiencyRules``
  (k of median + k MAD, the expert trials needed, K, thresholds set by hand).

Both are shared by every station of the store. Trainee metrics need no table: they are
stored with each trial's ``metrics`` (``metrics.trainee``).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from sinusim.server.storage.types import JsonDoc, RowIdType, UtcDateTime

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "assessment_experts",
        sa.Column("subject_id", RowIdType, sa.ForeignKey("subjects.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("marked_at", UtcDateTime, nullable=False),
    )
    op.create_table(
        "assessment_settings",
        sa.Column("name", sa.Text, primary_key=True),
        sa.Column("doc", JsonDoc, nullable=False),
        sa.Column("updated_at", UtcDateTime, nullable=False),
    )


def downgrade() -> None:
    raise NotImplementedError("revisions do not downgrade: restore a backup")
