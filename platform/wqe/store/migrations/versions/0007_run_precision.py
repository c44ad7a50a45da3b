"""run precision: ``runs.precision``, the precision a run's matrix products used

A run whose spec asks ``precision = "auto"`` computes in fp32 or bf16 as the machine that trains it decides
(``wqe.rl.precision``); the trainer reports the answer (``RunResult.precision``) and the worker now stores it
with the run's end, so the ``runs`` export says which runs of a study were bf16. Runs that ended before this
schema keep NULL (their spec's ``precision`` says it unless it was ``auto``).

SQLite adds and drops the column with ``ALTER TABLE`` (https://www.sqlite.org/lang_altertable.html: DROP COLUMN
since 3.35): no table rebuild, which would drop ``runs`` with foreign keys on and cascade to its test points.

Revision ID: 0007
Revises: 0006
Create Date: 2027-02-15 12:00:00
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("runs", sa.Column("precision", sa.String(length=10), nullable=True))


def downgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        op.execute("ALTER TABLE runs DROP COLUMN precision")
    else:
        op.drop_column("runs", "precision")
