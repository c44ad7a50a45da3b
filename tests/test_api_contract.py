"""The OpenAPI document is true: a third-party fuzzer, schemathesis 4 with every check, against ``platform serve``
on a real small database, finds nothing (undocumented statuses or content types, bodies that violate their
schema, schema-valid requests rejected, invalid ones accepted, 5xx).

Reproduce by hand: ``platform serve --db sqlite:///wqe.db`` and
``schemathesis run http://127.0.0.1:8000/openapi.json --checks all``.
"""

import importlib.util
import os
import subprocess
import sys

import pytest

from helpers import SUBPROCESS_ENV, new_study
from test_web import serve

HAVE_SCHEMATHESIS = importlib.util.find_spec("schemathesis") is not None
IN_CI = os.environ.get("CI") == "true"

#: Cases per operation and phase: small, so the test takes seconds; the seed makes a failure reproducible
#: (``schemathesis run ... --seed``). Raise both by hand to fuzz harder.
MAX_EXAMPLES = 5
SEED = 20240

SPEC = """
description = "contract"
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 1
steps = 200
test_interval = 1
metric_window = 2

[members]
source = "inline"
defaults = { hidden1 = 4, hidden2 = 4, observation_steps = 50 }
[members.groups]
"<g>" = [{ role = "good" }, { activation = "softmax", role = "bad" }]
"""


@pytest.fixture(scope="module")
def contract_db(tmp_path_factory):
    from wqe.study.worker import work

    url = f"sqlite:///{tmp_path_factory.mktemp('contract') / 'wqe.db'}"
    new_study(url, SPEC, "trained <b>&")  # a real tiny study, trained
    work(url)
    new_study(url, SPEC, "not started")  # and one whose runs are all pending: the empty responses
    return url


@pytest.mark.skipif(not HAVE_SCHEMATHESIS and not IN_CI,
                    reason="schemathesis is not installed (pip install 'schemathesis>=4,<5'); CI runs this test")
def test_schemathesis_finds_nothing(contract_db, tmp_path):
    if not HAVE_SCHEMATHESIS:
        pytest.fail("CI=true but schemathesis is not installed: pip install 'schemathesis>=4,<5'")
    from wqe.web.app import create_app

    operations = sum(len(methods) for methods in create_app(contract_db).openapi()["paths"].values())
    with serve(contract_db) as base:
        proc = subprocess.run(
            [sys.executable, "-m", "schemathesis.cli", "run", f"{base}/openapi.json", "--checks", "all",
             "--max-examples", str(MAX_EXAMPLES), "--seed", str(SEED), "--workers", "1", "--no-color",
             "--wait-for-schema", "60", "--request-timeout", "30"],
            cwd=tmp_path, env=SUBPROCESS_ENV, capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0 and "No issues found" in out, out[-6000:]
    assert f"Tested: {operations}" in out, out[-3000:]  # every documented operation was reached
