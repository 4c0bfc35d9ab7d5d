"""The schema of SinuSim 0.1 before migrations (hand-written SQL): trials, events, samples, presets, subjects.

A database made by that version has these tables and no ``alembic_version``;
the server stamps it with this revision and upgrades it from here.

Revision ID: 0001
Revises:
Create Date: 2026-11-02
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from sinusim.server.storage.types import JsonDoc, RowIdType, UtcDateTime

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

_SAMPLE_COLUMNS = (
    ("t", sa.Float, False), ("position_m", sa.Float, True), ("reference_m", sa.Float, True),
    ("force_n", sa.Float, True), ("u_n", sa.Float, True), ("u_requested_n", sa.Float, True),
    ("region", sa.Integer, True), ("phase", sa.Text, True), ("tissue_force_n", sa.Float, True),
    ("solve_ms", sa.Float, True), ("status", sa.Text, True),
)


def upgrade() -> None:
    op.create_table(
        "trials",
        sa.Column("id", RowIdType, primary_key=True, autoincrement=True),
        sa.Column("subject", sa.Text, nullable=False),
        sa.Column("condition", sa.Text, nullable=False),
        sa.Column("notes", sa.Text, nullable=False),
        sa.Column("state", sa.Text, nullable=False),
        sa.Column("created_at", UtcDateTime, nullable=False),
        sa.Column("started_at", UtcDateTime),
        sa.Column("ended_at", UtcDateTime),
        sa.Column("params", JsonDoc, nullable=False),
        sa.Column("metrics", JsonDoc),
        sqlite_autoincrement=True,
    )
    op.create_index("trials_subject", "trials", ["subject"])
    op.create_index("trials_state", "trials", ["state"])
    op.create_table(
        "events",
        sa.Column("id", RowIdType, primary_key=True, autoincrement=True),
        sa.Column("trial_id", RowIdType, sa.ForeignKey("trials.id", ondelete="CASCADE"), nullable=False),
        sa.Column("t", sa.Float, nullable=False),
        sa.Column("kind", sa.Text, nullable=False),
        sa.Column("detail", sa.Text, nullable=False),
        sqlite_autoincrement=True,
    )
    op.create_index("events_trial", "events", ["trial_id"])
    op.create_table(
        "samples",
        sa.Column("trial_id", RowIdType, sa.ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("step", sa.Integer, primary_key=True),
        *(sa.Column(name, kind, nullable=nullable) for name, kind, nullable in _SAMPLE_COLUMNS),
        sqlite_with_rowid=False,
    )
    op.create_table(
        "presets",
        sa.Column("name", sa.Text, primary_key=True),
        sa.Column("created_at", UtcDateTime, nullable=False),
        sa.Column("params", JsonDoc, nullable=False),
    )
    op.create_table(
        "subjects",
        sa.Column("id", RowIdType, primary_key=True, autoincrement=True),
        sa.Column("name", sa.Text, nullable=False, unique=True),
        sa.Column("arm_params", JsonDoc, nullable=False),  # the latest calibration, JSON null without one
        sqlite_autoincrement=True,
    )


def downgrade() -> None:
    for table in ("subjects", "presets", "samples", "events", "trials"):
        op.drop_table(table)
