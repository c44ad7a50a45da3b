"""factor labels: ``runs.aggregation`` holds up to 200 characters (was 50)

A study's ``[factors]`` label each level's runs ``STRATEGY@NAME=VALUE...`` (``wqe.vocab.variants``), longer than the
strategies' names. SQLite does not enforce a VARCHAR's length, so only other databases (PostgreSQL) change.

Revision ID: 0006
Revises: 0005
Create Date: 2027-02-08 12:00:00
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        op.alter_column("runs", "aggregation", type_=sa.String(length=200), existing_type=sa.String(length=50),
                        existing_nullable=False)


def downgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        op.alter_column("runs", "aggregation", type_=sa.String(length=50), existing_type=sa.String(length=200),
                        existing_nullable=False)
