"""factor labels: ``runs.aggregation`` holds up to 200 characters (was 50)

A study's ``[factors]`` label each level's runs ``STRATEGY@NAME=VALUE...`` (``wqe.vocab.variants``), longer than the
strategies' names. PostgreSQL alters the column. SQLite enforces no length and keeps a column's declared type only
in its table's CREATE statement (https://www.sqlite.org/datatype3.html): that statement is rewritten in place, the
procedure SQLite documents for schema changes that leave the stored rows as they are
(https://www.sqlite.org/lang_altertable.html#otheralter; VARCHAR(50) and VARCHAR(200) have the same TEXT
affinity). Rebuilding the table instead (Alembic's batch mode) would drop ``runs`` with foreign keys on, and the
drop would cascade to every run's test points and episodes.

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


def _sqlite_declared_type(old: str, new: str) -> None:
    """Rewrite ``runs.aggregation``'s declared type in SQLite's stored CREATE TABLE statement."""
    bind = op.get_bind()
    sql = bind.exec_driver_sql("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = 'runs'").scalar()
    changed = sql.replace(f"aggregation {old} NOT NULL", f"aggregation {new} NOT NULL", 1)
    if changed == sql:
        return  # already so (a database whose runs table was made with the new type)
    version = bind.exec_driver_sql("PRAGMA schema_version").scalar()
    bind.exec_driver_sql("PRAGMA writable_schema = ON")
    bind.exec_driver_sql("UPDATE sqlite_master SET sql = ? WHERE type = 'table' AND name = 'runs'", (changed,))
    bind.exec_driver_sql(f"PRAGMA schema_version = {int(version) + 1}")  # every connection re-reads the schema
    bind.exec_driver_sql("PRAGMA writable_schema = OFF")


def upgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        _sqlite_declared_type("VARCHAR(50)", "VARCHAR(200)")
    else:
        op.alter_column("runs", "aggregation", type_=sa.String(length=200), existing_type=sa.String(length=50),
                        existing_nullable=False)


def downgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        _sqlite_declared_type("VARCHAR(200)", "VARCHAR(50)")
    else:
        op.alter_column("runs", "aggregation", type_=sa.String(length=50), existing_type=sa.String(length=200),
                        existing_nullable=False)
