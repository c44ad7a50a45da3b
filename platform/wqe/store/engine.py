"""Storage behind one small interface: an SQLAlchemy engine for a URL, the schema owner, sessions.

SQLite (``wqe.db`` in the current folder) by default, or any SQLAlchemy URL (``--db URL`` / ``WQE_DB``), such
as ``postgresql+psycopg://user@host/db`` for many machines. SQLite connections get WAL mode and a busy timeout
at connection time, so workers and readers do not trip over each other.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError
from sqlalchemy.orm import Session, sessionmaker

if TYPE_CHECKING:  # alembic is imported only where migrations run
    from alembic.config import Config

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


def mask_url(url: str) -> str:
    """``url`` with its password shown as ``***``, whatever it holds (an unencoded ``@`` included): for messages."""
    if url.startswith("sqlite"):  # no password; a file name may hold ':' and '@'
        return url
    m = re.match(r"^([A-Za-z][\w+.-]*://)([^?]*)@([^@?]*(?:\?.*)?)$", url)
    if not m or ":" not in m.group(2):
        return url
    return f"{m.group(1)}{m.group(2).split(':', 1)[0]}:***@{m.group(3)}"


def mask_urls(text: str) -> str:
    """``text`` with the password of every URL in it shown as ``***`` (a driver's message may quote its DSN)."""
    return re.sub(r"([A-Za-z][\w+.-]*://[^\s:/@'\"]*):[^\s'\"]*@", r"\1:***@", text)


def scrub(message: str, url: URL) -> str:
    """``message`` (a driver's, which may quote what it was given) without ``url``'s password, plain or
    percent-encoded, and with every URL's password masked."""
    message = mask_urls(message)
    if url.password:  # (as a whole word only: a short password must not blank out the letters of the message)
        for secret in {str(url.password), quote(str(url.password), safe="")}:
            message = re.sub(rf"(?<![A-Za-z0-9]){re.escape(secret)}(?![A-Za-z0-9])", "***", message)
    return message


def database_url(url: str | None = None) -> str:
    """The URL to use: the argument, else ``WQE_DB``, else ``sqlite:///wqe.db``."""
    return url or os.environ.get("WQE_DB") or DEFAULT_URL


def make_engine(url: str | None = None, read_only: bool = False) -> Engine:
    """An engine for ``url``; SQLite gets WAL, a busy timeout and foreign keys on every connection."""
    url = database_url(url)
    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError):  # (a port that is not a number is a ValueError)
        raise StoreError(f"bad database URL {mask_url(url)!r}: expected e.g. sqlite:///wqe.db or "
                         "postgresql+psycopg://user@host/db (percent-encode special characters)") from None
    if parsed.host and "@" in parsed.host:  # an unencoded '@' in the password: the rest of it became the host
        raise StoreError(f"bad database URL {mask_url(url)!r}: its host holds an '@': percent-encode '@' in the "
                         "password as %40")
    kwargs: dict = {}
    if parsed.get_backend_name() == "sqlite" and "/" in url.partition("?")[2]:
        # The URL's query would begin inside the path and silently name another file.
        raise StoreError(f"bad database URL {url!r}: a '?' in a SQLite path is written %3F in the URL (and '%' %25)")
    if parsed.get_backend_name() == "sqlite":
        db = parsed.database
        if db and db != ":memory:":
            folder = Path(db).expanduser().resolve().parent
            if not folder.is_dir():
                raise StoreError(f"bad database URL {mask_url(url)!r}: folder {folder} does not exist")
            if read_only:
                if not Path(db).exists():
                    raise StoreError(f"no database at {db}")
                # A URI's path is percent-encoded: a '#', '?' or '%' in it would otherwise open another file.
                parsed = parsed.set(database=f"file:{quote(str(Path(db).resolve()))}?mode=ro", query={"uri": "true"})
        kwargs["connect_args"] = {"timeout": BUSY_TIMEOUT_MS / 1000}
    else:
        kwargs["pool_pre_ping"] = True
    try:
        engine = create_engine(parsed, **kwargs)
    except (NoSuchModuleError, ModuleNotFoundError, ImportError) as err:
        raise StoreError(f"bad database URL {mask_url(url)!r}: {scrub(str(err), parsed)}") from None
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


def alembic_config(engine: Engine) -> Config:
    """Alembic's configuration for wqe's migrations on ``engine``, with wqe's own version table."""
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
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise StoreError(f"cannot open database {engine.url.render_as_string(hide_password=True)}: "
                         f"{scrub(first, engine.url)}") from None


def _check_not_newer(engine: Engine, rev: str | None) -> None:
    """StoreError if ``rev`` is a revision this code does not know: a newer wqe wrote it, and no command of this
    one may write there (Alembic could not migrate it anyway)."""
    from alembic.script import ScriptDirectory
    from alembic.util import CommandError

    if rev is None:
        return
    try:
        known = ScriptDirectory(str(MIGRATIONS)).get_revision(rev) is not None
    except CommandError:  # (alembic's ResolutionError is one: no such revision)
        known = False
    if not known:
        raise StoreError(f"database {engine.url.render_as_string(hide_password=True)} is at schema {rev}, newer "
                         f"than this wqe ({head_revision()}): upgrade wqe")


def upgrade(engine: Engine) -> None:
    """Bring the schema to the newest revision (the schema owner: ``study create``/``study run``)."""
    from alembic import command

    from sqlalchemy import text

    rev = current_revision(engine)  # (a clear error first if the database is unreachable)
    _check_not_newer(engine, rev)
    if rev is None:
        # A database new to wqe gets the head schema in one go, then the revision stamp, rather than every
        # migration from 0001 (whose table "studies" would collide with Optuna's if Optuna got there first).
        from wqe.store.models import Base

        Base.metadata.create_all(engine)
        command.stamp(alembic_config(engine), "head")
        return
    with engine.begin() as conn:
        if _legacy_revision(conn):  # schema 0001/0002 kept its revision in Alembic's default table: move it
            conn.execute(text(f"ALTER TABLE alembic_version RENAME TO {VERSION_TABLE}"))
            if conn.dialect.name == "postgresql":  # its key's name would block Optuna's table of that name
                conn.execute(text(f"ALTER TABLE {VERSION_TABLE} RENAME CONSTRAINT alembic_version_pkc "
                                  f"TO {VERSION_TABLE}_pkc"))
    command.upgrade(alembic_config(engine), "head")


def check_schema(engine: Engine) -> None:
    """Raise StoreError unless the schema is at this code's revision (workers never migrate)."""
    rev, head = current_revision(engine), head_revision()
    if rev != head:
        _check_not_newer(engine, rev)  # the head is known by definition: only another revision may be newer
        what = "has no wqe schema" if rev is None else f"is at schema {rev}, this wqe expects {head}"
        raise StoreError(f"database {engine.url.render_as_string(hide_password=True)} {what}: "
                         "run 'platform study create' or 'platform db upgrade' first")


def sessions(engine: Engine) -> sessionmaker[Session]:
    """A session factory bound to ``engine``."""
    return sessionmaker(engine, expire_on_commit=False)
