"""Fixtures shared by the test modules: one torch thread, and the SQLite and PostgreSQL databases."""

import os
import uuid

import pytest
from sqlalchemy import create_engine, text

PG_ADMIN = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"


@pytest.fixture(autouse=True)
def one_thread():
    """Every test trains on one torch thread, as a worker process does (and exact equality needs)."""
    import torch

    torch.set_num_threads(1)


def _pg_available():
    try:
        eng = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
        with eng.connect() as c:
            c.execute(text("SELECT 1"))
        eng.dispose()
        return True
    except Exception as err:  # noqa: BLE001
        return str(err).splitlines()[0]


@pytest.fixture
def pg_url():
    ok = _pg_available()
    if ok is not True:
        if os.environ.get("CI") == "true":
            pytest.fail(f"PostgreSQL on 127.0.0.1:5432 is required under CI and is not answering: {ok}")
        pytest.skip(f"no PostgreSQL server on 127.0.0.1:5432 ({ok})")
    name = f"wqe_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    # A fresh engine: the server may have been restarted meanwhile.
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT", pool_pre_ping=True)
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture
def sqlite_url(tmp_path):
    return f"sqlite:///{tmp_path / 'wqe.db'}"


