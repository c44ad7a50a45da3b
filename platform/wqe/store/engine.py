"""Storage behind one small interface: an SQLAlchemy engine for a URL, the schema owner, sessions.

SQLite (``wqe.db`` in the current folder) by default, or any SQLAlchemy URL (``--db URL`` / ``WQE_DB``), such
as ``postgresql+psycopg://user@host/db`` for many machines. SQLite connections get WAL mode and a busy timeout
at connection time, so workers and readers do not trip over each other.
"""

from __future__ import annotations

import os
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError
from sqlalchemy.orm import Session, sessionmaker

DEFAULT_URL = "sqlite:///wqe.db"
MIGRATIONS = Path(__file__).with_name("migrations")
#: wqe's Alembic version table. Not Alembic's default ``alembic_version``: Optuna's storage (tuning studies keep
#: theirs on the same URL) uses that one.
VERSION_TABLE = "wqe_alembic_version"
#: Revisions stored in ``alembic_version`` before wqe had its own version table (schema 0001 and 0002).
_LEGACY_REVISIONS = ("0001", "0002")
BUSY_TIMEOUT_MS = 30_000


class StoreError(RuntimeError):
    """The database cannot be used as asked; the message is one line."""


def database_url(url: str | None = None) -> str:
    """The URL to use: the argument, else ``WQE_DB``, else ``sqlite:///wqe.db``."""
    return url or os.environ.get("WQE_DB") or DEFAULT_URL


def make_engine(url: str | None = None, read_only: bool = False) -> Engine:
    """An engine for ``url``; SQLite gets WAL, a busy timeout and foreign keys on every connection."""
    url = database_url(url)
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise StoreError(f"bad database URL {url!r}: expected e.g. sqlite:///wqe.db or "
                         "postgresql+psycopg://user@host/db") from None
    kwargs: dict = {}
    if parsed.get_backend_name() == "sqlite":
        db = parsed.database
        if db and db != ":memory:":
            folder = Path(db).expanduser().resolve().parent
            if not folder.is_dir():
                raise StoreError(f"bad database URL {url!r}: folder {folder} does not exist")
            if read_only:
                if not Path(db).exists():
                    raise StoreError(f"no database at {db}")
                parsed = parsed.set(database=f"file:{Path(db).resolve()}?mode=ro", query={"uri": "true"})
        kwargs["connect_args"] = {"timeout": BUSY_TIMEOUT_MS / 1000}
    else:
        kwargs["pool_pre_ping"] = True
    try:
        engine = create_engine(parsed, **kwargs)
    except (NoSuchModuleError, ModuleNotFoundError, ImportError) as err:
        raise StoreError(f"bad database URL {url!r}: {err}") from None
    if parsed.get_backend_name() == "sqlite":
        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record) -> None:  # noqa: ANN001
            # SQLAlchemy emits BEGIN itself (below), so a claim can ask for BEGIN IMMEDIATE.
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            if not read_only:
                cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn) -> None:  # noqa: ANN001
            # A claim takes the write lock up front (BEGIN IMMEDIATE): no two workers read the same pending run.
            conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("sqlite_immediate") else "BEGIN")
    elif read_only and parsed.get_backend_name() == "postgresql":
        @event.listens_for(engine, "connect")
        def _pg_read_only(dbapi_conn, _record) -> None:  # noqa: ANN001
            cur = dbapi_conn.cursor()
            cur.execute("SET SESSION CHARACTERISTICS AS TRANSACTION READ ONLY")
            cur.close()
            dbapi_conn.commit()
    return engine


def _alembic_config(engine: Engine):  # noqa: ANN202
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["engine"] = engine
    cfg.attributes["version_table"] = VERSION_TABLE
    return cfg


def _legacy_revision(conn) -> str | None:  # noqa: ANN001
    """wqe's revision in the old shared ``alembic_version`` table (a database of schema 0001 or 0002), or None."""
    from sqlalchemy import inspect, text

    names = set(inspect(conn).get_table_names())
    if "alembic_version" not in names or VERSION_TABLE in names:
        return None
    revs = conn.execute(text("SELECT version_num FROM alembic_version")).scalars().all()
    return revs[0] if len(revs) == 1 and revs[0] in _LEGACY_REVISIONS else None


def head_revision() -> str:
    """The newest schema revision this code knows."""
    from alembic.script import ScriptDirectory

    return ScriptDirectory(str(MIGRATIONS)).get_current_head()


def current_revision(engine: Engine) -> str | None:
    """The schema revision the database is at (None for an empty database)."""
    from alembic.runtime.migration import MigrationContext

    try:
        with engine.connect() as conn:
            return (MigrationContext.configure(conn, opts={"version_table": VERSION_TABLE}).get_current_revision()
                    or _legacy_revision(conn))
    except Exception as err:  # noqa: BLE001 - any driver error becomes one line
        raise StoreError(f"cannot open database {engine.url.render_as_string(hide_password=True)}: "
                         f"{str(err).splitlines()[0]}") from None


def upgrade(engine: Engine) -> None:
    """Bring the schema to the newest revision (the schema owner: ``study create``/``study run``)."""
    from alembic import command

    from sqlalchemy import text

    if current_revision(engine) is None:  # (a clear error first if the database is unreachable)
        # A database new to wqe gets the head schema in one go, then the revision stamp, rather than every
        # migration from 0001 (whose table "studies" would collide with Optuna's if Optuna got there first).
        from wqe.store.models import Base

        Base.metadata.create_all(engine)
        command.stamp(_alembic_config(engine), "head")
        return
    with engine.begin() as conn:
        if _legacy_revision(conn):  # schema 0001/0002 kept its revision in Alembic's default table: move it
            conn.execute(text(f"ALTER TABLE alembic_version RENAME TO {VERSION_TABLE}"))
            if conn.dialect.name == "postgresql":  # its key's name would block Optuna's table of that name
                conn.execute(text(f"ALTER TABLE {VERSION_TABLE} RENAME CONSTRAINT alembic_version_pkc "
                                  f"TO {VERSION_TABLE}_pkc"))
    command.upgrade(_alembic_config(engine), "head")


def check_schema(engine: Engine) -> None:
    """Raise StoreError unless the schema is at this code's revision (workers never migrate)."""
    rev, head = current_revision(engine), head_revision()
    if rev != head:
        what = "has no wqe schema" if rev is None else f"is at schema {rev}, this wqe expects {head}"
        raise StoreError(f"database {engine.url.render_as_string(hide_password=True)} {what}: "
                         "run 'platform study create' or 'platform db upgrade' first")


def sessions(engine: Engine) -> sessionmaker[Session]:
    """A session factory bound to ``engine``."""
    return sessionmaker(engine, expire_on_commit=False)
