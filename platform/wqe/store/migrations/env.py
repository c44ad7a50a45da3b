"""Alembic environment: migrations run on the engine handed over by wqe.store.engine.upgrade."""

from alembic import context

from wqe.store.models import Base

config = context.config
engine = config.attributes["engine"]
with engine.begin() as connection:
    context.configure(connection=connection, target_metadata=Base.metadata,
                      version_table=config.attributes.get("version_table", "wqe_alembic_version"),
                      render_as_batch=connection.dialect.name == "sqlite")
    with context.begin_transaction():
        context.run_migrations()
