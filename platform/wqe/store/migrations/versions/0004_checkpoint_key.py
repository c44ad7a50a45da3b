"""checkpoint keys: each study keeps the key its runs' checkpoint files are authenticated with

New: ``wqe_studies.checkpoint_key`` (32 random bytes; HMAC-SHA256 of every checkpoint file of the study's runs).
Existing studies get a fresh key each: checkpoints written before this schema carry no HMAC and are refused
anyway (their runs restart from step 0, logged). The column stays nullable so that SQLite adds it in place
(a NOT NULL change would rebuild ``wqe_studies``, which every other table references); wqe fills it for every
study it creates.

Revision ID: 0004
Revises: 0003
Create Date: 2027-01-20 12:00:00
"""
from __future__ import annotations

import secrets

import sqlalchemy as sa
from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("wqe_studies") as batch:
        batch.add_column(sa.Column("checkpoint_key", sa.LargeBinary(), nullable=True))
    studies = sa.table("wqe_studies", sa.column("id", sa.Integer()), sa.column("checkpoint_key", sa.LargeBinary()))
    conn = op.get_bind()
    for (study_id,) in conn.execute(sa.select(studies.c.id)).all():
        conn.execute(studies.update().where(studies.c.id == study_id).values(checkpoint_key=secrets.token_bytes(32)))


def downgrade() -> None:
    with op.batch_alter_table("wqe_studies") as batch:
        batch.drop_column("checkpoint_key")
