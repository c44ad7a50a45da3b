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
