"""study estimates: what ``platform study create`` measured a study would cost, and on which machine

New: ``wqe_estimates`` (one row per recorded estimate of a study: CPU-hours, wall time on N workers, peak memory
per worker, checkpoint disk at the peak, the CPU model, torch's CPU capability, the device and when). Existing
studies have none (``platform study estimate NAME`` prints one without recording it).

Revision ID: 0005
Revises: 0004
Create Date: 2027-02-01 12:00:00
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "wqe_estimates",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("measured_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("cpu_model", sa.String(length=200), nullable=False),
        sa.Column("cpu_capability", sa.String(length=50), nullable=False),
        sa.Column("device", sa.String(length=200), nullable=False),
        sa.Column("workers", sa.Integer(), nullable=False),
        sa.Column("pack", sa.Integer(), nullable=False),
        sa.Column("runs", sa.Integer(), nullable=False),
        sa.Column("pilot_seconds", sa.Float(), nullable=False),
        sa.Column("cpu_hours", sa.Float(), nullable=False),
        sa.Column("wall_seconds", sa.Float(), nullable=False),
        sa.Column("peak_memory_mb", sa.Float(), nullable=False),
        sa.Column("checkpoint_mb", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(["study_id"], ["wqe_studies.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_wqe_estimates_study_id", "wqe_estimates", ["study_id"])


def downgrade() -> None:
    op.drop_index("ix_wqe_estimates_study_id", "wqe_estimates")
    op.drop_table("wqe_estimates")
