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
                                        ("WQE_MAX_ATTEMPTS", "1.5")])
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
    from wqe.study.lease import lease_seconds

    assert lease_seconds({}) == 120.0 and lease_seconds({"WQE_LEASE_SECONDS": " 10 "}) == 10.0
    assert queue.max_attempts({}) == 3 and queue.max_attempts({"WQE_MAX_ATTEMPTS": "1"}) == 1
    with pytest.raises(ConfigError, match="at least 10"):
        lease_seconds({"WQE_LEASE_SECONDS": "9.9"})
    with pytest.raises(ConfigError, match="WQE_LEASE_SECONDS='inf'"):
        lease_seconds({"WQE_LEASE_SECONDS": "inf"})
    # Importing with a bad variable does not crash (the command line says why); a good one is used as is.
    code = "import wqe.study.queue as q; print(q.LEASE_SECONDS, q.MAX_ATTEMPTS)"
    for env, shown in (({"WQE_LEASE_SECONDS": "abc", "WQE_MAX_ATTEMPTS": "x"}, "120.0 3"),
                       ({"WQE_LEASE_SECONDS": "30", "WQE_MAX_ATTEMPTS": "5"}, "30.0 5")):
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
