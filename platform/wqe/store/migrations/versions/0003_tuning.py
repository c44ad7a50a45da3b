"""tuning studies: wqe's tables make room for Optuna's on the same database, and the tuner tables

Optuna's RDB storage (which tuning studies keep on the study's own URL, so ``optuna-dashboard URL`` opens
them) owns a table ``studies`` and Alembic's default version table: ``studies`` becomes ``wqe_studies`` (on
PostgreSQL with its key, index and sequence names, which share one namespace with Optuna's), and wqe's
version table is ``wqe_alembic_version`` (``wqe.store.engine`` moves an old one over before migrating).
New: ``runs.compute_seconds``, ``wqe_tuners`` (one row per tuner stream) and ``wqe_tuning_runs`` (each trial and retrain run).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16 12:00:00
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None

_PG_RENAMES = (("INDEX", "studies_pkey", "wqe_studies_pkey"), ("INDEX", "studies_name_key", "wqe_studies_name_key"),
               ("SEQUENCE", "studies_id_seq", "wqe_studies_id_seq"))


def upgrade() -> None:
    op.rename_table("studies", "wqe_studies")
    if op.get_bind().dialect.name == "postgresql":
        for kind, old, new in _PG_RENAMES:
            op.execute(f"ALTER {kind} IF EXISTS {old} RENAME TO {new}")
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("compute_seconds", sa.Float(), nullable=True))
    op.create_table(
        "wqe_tuners",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("tuner", sa.String(length=100), nullable=False),
        sa.Column("seed", sa.Integer(), nullable=False),
        sa.Column("optuna_study", sa.String(length=400), nullable=False),
        sa.Column("lock_owner", sa.String(length=200), nullable=True),
        sa.Column("lock_until", sa.DateTime(timezone=True), nullable=True),
        sa.Column("finished", sa.Boolean(), nullable=False),
        sa.Column("note", sa.Text(), nullable=True),
        sa.ForeignKeyConstraint(["study_id"], ["wqe_studies.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("optuna_study"),
    )
    op.create_index("ix_wqe_tuners_study_id", "wqe_tuners", ["study_id"])
    op.create_table(
        "wqe_tuning_runs",
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("tuner_id", sa.Integer(), nullable=False),
        sa.Column("role", sa.String(length=20), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("optuna_trial_id", sa.Integer(), nullable=True),
        sa.Column("state", sa.String(length=20), nullable=False),
        sa.Column("value", sa.Float(), nullable=True),
        sa.Column("steps", sa.Integer(), nullable=True),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["tuner_id"], ["wqe_tuners.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("run_id"),
    )
    op.create_index("ix_wqe_tuning_runs_tuner_id", "wqe_tuning_runs", ["tuner_id"])
    op.create_index("uq_wqe_tuning_runs_trial", "wqe_tuning_runs", ["tuner_id", "number"], unique=True,
                    sqlite_where=sa.text("role = 'trial'"), postgresql_where=sa.text("role = 'trial'"))


def downgrade() -> None:
    op.drop_index("uq_wqe_tuning_runs_trial", "wqe_tuning_runs")
    op.drop_index("ix_wqe_tuning_runs_tuner_id", "wqe_tuning_runs")
    op.drop_table("wqe_tuning_runs")
    op.drop_index("ix_wqe_tuners_study_id", "wqe_tuners")
    op.drop_table("wqe_tuners")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("compute_seconds")
    if op.get_bind().dialect.name == "postgresql":
        for kind, old, new in _PG_RENAMES:
            op.execute(f"ALTER {kind} IF EXISTS {new} RENAME TO {old}")
    op.rename_table("wqe_studies", "studies")
