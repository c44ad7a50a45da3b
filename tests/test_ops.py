"""Operations hardening (issue 29): settings from the environment, database URLs, schema versions, paths and names
that reach the store. Each bad input is one line on stderr and a non-zero exit, never a traceback."""

import subprocess
import sys

import pytest

from helpers import SUBPROCESS_ENV


def platform(*args, env=None, cwd=None):
    """``platform ARGS`` in a subprocess; returns (exit code, stdout, stderr)."""
    out = subprocess.run([sys.executable, "-m", "wqe.cli", *args], env={**SUBPROCESS_ENV, **(env or {})},
                         capture_output=True, text=True, timeout=300, cwd=cwd)
    return out.returncode, out.stdout, out.stderr


def one_line_error(code, err):
    """The command failed with one ``error: ...`` line and no traceback."""
    assert code != 0 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


# ------------------------------------------------------------------------- WQE_LEASE_SECONDS, WQE_MAX_ATTEMPTS
@pytest.mark.parametrize("name,value", [("WQE_LEASE_SECONDS", "abc"), ("WQE_LEASE_SECONDS", "-5"),
                                        ("WQE_LEASE_SECONDS", "3"), ("WQE_LEASE_SECONDS", "nan"),
                                        ("WQE_MAX_ATTEMPTS", "abc"), ("WQE_MAX_ATTEMPTS", "0"),
                                        ("WQE_MAX_ATTEMPTS", "1.5"), ("WQE_STOP_GRACE_SECONDS", "abc"),
                                        ("WQE_STOP_GRACE_SECONDS", "-1")])
def test_a_bad_lease_or_attempts_variable_is_one_line_naming_it(tmp_path, name, value):
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    commands = [["study", "list"], ["worker"], ["db", "upgrade"]] if value == "abc" else [["study", "list"]]
    for args in commands:
        line = one_line_error(*platform(*args, "--db", url, env={name: value})[::2])
        assert name in line and repr(value) in line, line
    assert not (tmp_path / "wqe.db").exists()  # refused before anything was opened


def test_good_lease_and_attempts_variables_are_read():
    from wqe.rl.config import ConfigError
    from wqe.study import queue
    from wqe.study.lease import lease_seconds, stop_grace_seconds

    assert lease_seconds({}) == 120.0 and lease_seconds({"WQE_LEASE_SECONDS": " 10 "}) == 10.0
    assert queue.max_attempts({}) == 3 and queue.max_attempts({"WQE_MAX_ATTEMPTS": "1"}) == 1
    with pytest.raises(ConfigError, match="at least 10"):
        lease_seconds({"WQE_LEASE_SECONDS": "9.9"})
    with pytest.raises(ConfigError, match="WQE_LEASE_SECONDS='inf'"):
        lease_seconds({"WQE_LEASE_SECONDS": "inf"})
    # Importing with a bad variable does not crash (the command line says why); a good one is used as is.
    assert stop_grace_seconds({}) == 30.0 and stop_grace_seconds({"WQE_STOP_GRACE_SECONDS": "0"}) == 0.0
    code = ("import wqe.study.queue as q, wqe.study.pool as p; import wqe.study.ray_executor; "
            "print(q.LEASE_SECONDS, q.MAX_ATTEMPTS, p.STOP_GRACE_S)")
    for env, shown in (({"WQE_LEASE_SECONDS": "abc", "WQE_MAX_ATTEMPTS": "x", "WQE_STOP_GRACE_SECONDS": "y"},
                        "120.0 3 30.0"),
                       ({"WQE_LEASE_SECONDS": "30", "WQE_MAX_ATTEMPTS": "5", "WQE_STOP_GRACE_SECONDS": "7"},
                        "30.0 5 7.0")):
        out = subprocess.run([sys.executable, "-c", code], env={**SUBPROCESS_ENV, **env}, capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0 and out.stdout.split() == shown.split(), out.stderr


# ------------------------------------------------------------------------------------- names the store keeps
def stored_names(url):
    """The names of the studies stored at ``url`` ([] when it has no wqe schema yet)."""
    from sqlalchemy import inspect, select

    from wqe.store.engine import make_engine
    from wqe.store.models import Study

    engine = make_engine(url)
    try:
        if "wqe_studies" not in inspect(engine).get_table_names():
            return []
        with engine.connect() as c:
            return list(c.scalars(select(Study.name)))
    finally:
        engine.dispose()


def write_spec(folder, group="pair", description="tiny"):
    """The tiny study's spec with its one group named ``group``; returns its path."""
    from helpers import tiny_spec

    text = tiny_spec(runs=1, steps=200).replace("pair = [", f"{json_str(group)} = [", 1)
    text = text.replace('description = "tiny"', f"description = {json_str(description)}")
    path = folder / "tiny.toml"
    path.write_text(text)
    return path


def json_str(text):
    """``text`` as a TOML basic string (JSON escapes are valid TOML escapes for these characters)."""
    import json

    return json.dumps(text)


@pytest.mark.parametrize("name", [".", "..", "a\u202eb", "a\u2066b", "a\u200fb", "a\u061cb", "a\x07b", "a\x7fb",
                                  "a/b", "x" * 201])
def test_bad_study_names_are_one_line_and_store_nothing(tmp_path, name):
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    line = one_line_error(*platform("study", "create", str(write_spec(tmp_path)), "--name", name, "--db", url)[::2])
    assert "bad study name" in line
    assert stored_names(url) == []


def test_names_at_their_limits_are_stored_on_postgresql(pg_url, tmp_path):
    # The longest names the columns hold (study 200, group 100 characters), and a name with non-ASCII letters.
    spec = write_spec(tmp_path, group="g" * 100)
    code, out, err = platform("study", "create", str(spec), "--name", "é" * 200, "--db", pg_url)
    assert code == 0, err
    assert stored_names(pg_url) == ["é" * 200]


@pytest.mark.parametrize("group,shown", [("g" * 101, "at most 100"), ("a\x00b", "NUL"),
                                         ("a\u202eb", "control character"), ("", "empty")])
def test_bad_group_names_are_one_line_on_postgresql(pg_url, tmp_path, group, shown):
    line = one_line_error(*platform("study", "create", str(write_spec(tmp_path, group=group)), "--db", pg_url)[::2])
    assert "group" in line and shown in line, line
    assert stored_names(pg_url) == []


def test_a_nul_anywhere_in_a_spec_is_one_line_on_postgresql(pg_url, tmp_path):
    spec = write_spec(tmp_path, description="a\x00b")
    line = one_line_error(*platform("study", "create", str(spec), "--db", pg_url)[::2])
    assert "'description'" in line and "NUL" in line, line


# ---------------------------------------------------------------------------------------- database URLs
@pytest.mark.parametrize("url", ["postgresql+psycopg://u:s3cret@127.0.0.1:1/x",  # nothing listens there
                                 "postgresql+psycopg://nobody:s3cret@127.0.0.1:5432/nowhere",  # no such role
                                 "mysql+nosuchdriver://u:s3cret@x/y",  # unknown driver
                                 "postgresql+psycopg://u:s3cret@127.0.0.1:port/x",  # a port that is no number
                                 "postgresql+psycopg://u:s3@cret@127.0.0.1:1/x",  # an '@' not percent-encoded
                                 "postgresql+psycopg://u:s3%25cret@127.0.0.1:1/x"])  # percent-encoded
def test_a_bad_database_url_is_one_line_without_its_password(url):
    for args in (["worker", "--db", url], ["study", "list", "--db", url], ["serve", "--db", url]):
        line = one_line_error(*platform(*args)[::2])
        for secret in ("s3cret", "cret", "s3%"):
            assert secret not in line, line
        assert "***" in line, line


def test_messages_mask_the_passwords_of_urls():
    from wqe.store.engine import mask_url, mask_urls

    assert mask_url("postgresql+psycopg://u:p@ss@h:5/d?sslmode=require") == "postgresql+psycopg://u:***@h:5/d?sslmode=require"
    assert mask_url("postgresql+psycopg://u@h/d") == "postgresql+psycopg://u@h/d"  # no password, nothing hidden
    assert mask_url("sqlite:///a:b@c.db") == "sqlite:///a:b@c.db"  # a file name, not a password
    assert mask_urls('dsn "postgresql://u:pw@h/d" and mysql://a:b@c') == 'dsn "postgresql://u:***@h/d" and mysql://a:***@c'


def test_a_driver_message_quoting_the_password_shows_it_masked():
    # psycopg's errors may quote the connection string it was given; a short password blanks out no other word.
    from sqlalchemy.engine import make_url

    from wqe.store.engine import scrub

    url = make_url("postgresql+psycopg://u:s3%2Fcret@h/d")
    assert scrub("bad dsn: password=s3/cret host=h, or s3%2Fcret.", url) == "bad dsn: password=*** host=h, or ***."
    assert scrub("password=e here", make_url("postgresql+psycopg://u:e@h/d")) == "password=*** here"


# ------------------------------------------------------------------------------- a database of a newer schema
def dump(url):
    """Every row of the SQLite database at ``url``, as SQL text (to compare before and after)."""
    import sqlite3

    con = sqlite3.connect(url.removeprefix("sqlite:///"))
    try:
        return "\n".join(con.iterdump())
    finally:
        con.close()


def test_a_database_of_a_newer_schema_is_left_alone_with_one_line(tmp_path):
    from wqe.store.engine import VERSION_TABLE, head_revision

    spec = write_spec(tmp_path)
    newer, good = f"sqlite:///{tmp_path / 'newer.db'}", f"sqlite:///{tmp_path / 'good.db'}"
    for url in (newer, good):
        code, _, err = platform("study", "create", str(spec), "--name", "s", "--no-estimate", "--db", url)
        assert code == 0, err
    import sqlite3

    con = sqlite3.connect(tmp_path / "newer.db")
    con.execute(f"UPDATE {VERSION_TABLE} SET version_num = '9999_from_a_newer_wqe'")  # a revision wqe has never had
    con.commit()
    con.close()
    before = dump(newer)
    message = f"is at schema 9999_from_a_newer_wqe, newer than this wqe ({head_revision()}): upgrade wqe"
    for args in (["study", "create", str(spec), "--name", "t", "--db", newer], ["study", "run", "s", "--db", newer],
                 ["db", "upgrade", "--db", newer], ["study", "copy", "s", "--from", good, "--to", newer],
                 ["study", "copy", "s", "--from", newer, "--to", f"sqlite:///{tmp_path / 'other.db'}"],
                 ["study", "list", "--db", newer], ["study", "status", "s", "--db", newer],
                 ["worker", "--db", newer], ["serve", "--db", newer]):
        line = one_line_error(*platform(*args)[::2])
        assert message in line and "db upgrade" not in line, (args, line)
        assert dump(newer) == before, args  # nothing changed


# ------------------------------------------------------------------------------------------ SQLite file paths
def test_a_sqlite_path_with_uri_characters_opens_read_only_the_same_file(tmp_path):
    from sqlalchemy import select, text
    from sqlalchemy.exc import OperationalError

    from wqe.store.engine import check_schema, make_engine
    from wqe.store.models import Study

    from urllib.parse import quote

    folder = tmp_path / "a#b?c%d"
    folder.mkdir()
    spec = write_spec(tmp_path)
    # Written as it is, the '?' would begin the URL's query and name another file: a one-line error.
    line = one_line_error(*platform("study", "create", str(spec), "--db", f"sqlite:///{folder / 'wqe.db'}")[::2])
    assert "%3F" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a#b?c%d", "tiny.toml"] and not any(folder.iterdir())
    url = f"sqlite:///{quote(str(folder / 'wqe.db'))}"  # the path percent-encoded, as URLs are
    code, _, err = platform("study", "create", str(spec), "--name", "s", "--no-estimate", "--db", url)
    assert code == 0, err
    assert (folder / "wqe.db").is_file()
    def files():  # (SQLite's -wal and -shm files come and go beside the database)
        return sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if not p.name.endswith(("-wal", "-shm")))

    made = files()
    engine = make_engine(url, read_only=True)  # what `platform serve` opens
    check_schema(engine)
    with engine.connect() as c:
        assert list(c.scalars(select(Study.name))) == ["s"]
        with pytest.raises(OperationalError, match="readonly"):
            c.execute(text("DELETE FROM wqe_studies"))
    engine.dispose()
    assert files() == made  # no other file was made


# ------------------------------------------------------------------------------------ NUL characters in the API
def test_a_nul_in_an_api_path_or_query_is_a_404_or_422_on_postgresql(pg_url):
    from fastapi.testclient import TestClient

    from helpers import new_study, tiny_spec
    from wqe.web.app import create_app

    new_study(pg_url, tiny_spec(runs=1, steps=200), "s")
    client = TestClient(create_app(pg_url), raise_server_exceptions=False, base_url="http://localhost")
    assert client.get("/api/studies/s").status_code == 200
    assert client.get("/api/studies/s/curves", params={"env": "pendulum", "group": "x"}).status_code == 200
    for path in ("/api/studies/a%00b", "/api/studies/a%00b/curves", "/api/studies/s/tables/final%00.csv",
                 "/api/studies/a%00b/runs", "/studies/a%00b"):
        r = client.get(path)
        assert r.status_code == 404, (path, r.status_code, r.text)
    for params in ({"env": "a\x00b"}, {"group": "\x00"}, {"env": "pendulum", "group": "x\x00"}):
        r = client.get("/api/studies/s/curves", params=params)
        assert r.status_code == 422 and "NUL" in r.text, (params, r.status_code, r.text)
    r = client.get("/api/studies/s/pairs", params={"a": "average", "b": "average", "env": "a\x00", "mode": "online"})
    assert r.status_code == 422, r.text
