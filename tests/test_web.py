"""The dashboard's API against a database filled by a tiny real study, and its pages in a real browser."""

import contextlib
import csv
import io
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from wqe.analysis import exports as T
from wqe.analysis.series import downsample
from wqe.store.engine import make_engine, sessions
from wqe.store.models import Run, Study, TestPoint
from wqe.study.worker import work
from wqe.web.app import create_app

from helpers import SUBPROCESS_ENV, new_study

SPEC = """
description = "<b>bold</b> & co"
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 2
steps = 300
test_interval = 1
metric_window = 2

[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8, observation_steps = 100 }
[members.groups]
"<script>alert(1)</script>" = [{ learning_rate = 1e-3, role = "good" }, { activation = "softmax", role = "bad" }]
"""
NAME = "<script>alert(1)<img src=x onerror=alert(2)>"
Q = __import__("urllib.parse").parse.quote(NAME, safe="")


@pytest.fixture(scope="module")
def filled_db(tmp_path_factory):
    d = tmp_path_factory.mktemp("web")
    url = f"sqlite:///{d / 'wqe.db'}"
    new_study(url, SPEC, NAME)
    work(url)
    return url


@pytest.fixture(scope="module")
def client(filled_db):
    return TestClient(create_app(filled_db), base_url="http://localhost")


def test_studies_and_study_detail(client):
    studies = client.get("/api/studies").json()
    assert [s["name"] for s in studies] == [NAME]
    assert studies[0]["runs"] == {"total": 4, "pending": 0, "running": 0, "done": 4, "failed": 0, "pruned": 0}
    d = client.get("/api/studies/" + Q).json()
    assert d["aggregations"] == ["average", "softmax_tderror"] and len(d["ensembles"]) == 1
    assert [m["role"] for m in d["ensembles"][0]["members"]] == ["good", "bad"]


def test_tables_equal_the_analysis_module(client, filled_db):
    api = client.get(f"/api/studies/{Q}/tables").json()
    with sessions(make_engine(filled_db))() as s:
        st = s.scalar(select(Study))
        ref = T.study_tables(s, st)
    for table in ("final", "regret", "paired"):
        assert len(api[table]) == len(ref[table])
        for a, b in zip(api[table], ref[table]):
            for k, v in b.items():
                if isinstance(v, float) and math.isfinite(v):
                    assert a[k] == pytest.approx(v), (table, k)
                elif not isinstance(v, float):
                    assert a[k] == v
    text = client.get(f"/api/studies/{Q}/tables/final.csv")
    assert text.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(text.text)))
    assert [float(r["mean"]) for r in rows] == pytest.approx([r["mean"] for r in ref["final"]])


def test_curves_are_mean_and_ci_over_runs(client, filled_db):
    curves = client.get(f"/api/studies/{Q}/curves").json()
    assert len(curves) == 2 and all(c["runs"] == 2 for c in curves)
    with sessions(make_engine(filled_db))() as s:
        for c in curves:
            ids = s.scalars(select(Run.id).where(Run.aggregation == c["aggregation"])).all()
            first = [tp.ret for tp in s.scalars(select(TestPoint).where(TestPoint.run_id.in_(ids), TestPoint.idx == 1))]
            assert c["step"][:2] == [0, 100] and c["mean"][1] == pytest.approx(np.mean(first))
    short = client.get(f"/api/studies/{Q}/curves", params={"max_points": 2}).json()
    assert all(c["step"] == [0, 300] for c in short)  # downsampled, first and last kept


def test_downsample_keeps_ends_and_bound():
    idx = downsample(10_000, 400)
    assert idx[0] == 0 and idx[-1] == 9_999 and len(idx) <= 400 and idx == sorted(set(idx))
    assert downsample(5, 400) == [0, 1, 2, 3, 4]


def test_weights_and_run_cursor(client):
    d = client.get("/api/studies/" + Q).json()
    ens = d["ensembles"][0]["id"]
    w = client.get(f"/api/studies/{Q}/weights", params={"ensemble_id": ens, "aggregation": "softmax_tderror",
                                                           "mode": "online"}).json()
    assert w["runs"] == 2 and len(w["weights"]) == 2 and len(w["weights"][0]) == 4
    for j in range(4):
        assert sum(w["weights"][k][j] for k in range(2)) == pytest.approx(1.0)
        assert sum(w["choice_fraction"][k][j] for k in range(2)) == pytest.approx(1.0)
    run_id = client.get(f"/api/studies/{Q}/runs").json()[0]["id"]
    p = client.get(f"/api/runs/{run_id}/points").json()
    assert len(p["tests"]) == 4 and len(p["episodes"]) == 3
    again = client.get(f"/api/runs/{run_id}/points", params={"after_test": p["next_test"],
                                                           "after_episode": p["next_episode"]}).json()
    assert again["tests"] == [] and again["episodes"] == []  # only new points travel
    tail = client.get(f"/api/runs/{run_id}/points", params={"after_test": 1, "after_episode": 2}).json()
    assert [t["idx"] for t in tail["tests"]] == [2, 3] and [e["episode"] for e in tail["episodes"]] == [3]


def test_unknown_ids_are_404_and_bad_params_422(client):
    for path in ("/api/studies/nope", "/studies/nope", "/api/runs/99999", "/runs/99999", "/api/runs/99999/points",
                 f"/api/studies/{Q}/tables/nope.csv",
                 f"/api/studies/{Q}/weights?ensemble_id=999&aggregation=average&mode=online",
                 "/api/studies/nope/pairs?a=average&b=tderror&env=pendulum&mode=online", "/api/runs/99999/points.csv",
                 "/api/studies/nope/runs.csv", "/api/studies/nope/version"):
        assert client.get(path).status_code == 404, path
        assert client.get(path).json()["detail"], path  # the documented NotFound body, also on CSV routes
    for path in ("/api/runs/abc", "/api/runs/1/points?after_test=-5", f"/api/studies/{Q}/curves?max_points=0",
                 f"/api/studies/{Q}/runs?status=weird", f"/api/studies/{Q}/runs?status=",
                 # enumerations are validated by FastAPI: a 422 in its declared HTTPValidationError shape
                 f"/api/studies/{Q}/weights?ensemble_id=999&aggregation=a&mode=b",
                 f"/api/studies/{Q}/weights?ensemble_id=1&aggregation=average&mode=sideways",
                 f"/api/studies/{Q}/curves?aggregation=mean", f"/api/studies/{Q}/pairs?a=x&b=average&env=e&mode=online",
                 f"/api/studies/{Q}/pairs?a=average&b=tderror&mode=online",
                 # beyond a 64-bit database integer (hypothesis found these gave a driver overflow, a 500)
                 "/api/runs/1/points?after_test=9223372036854775808", "/api/runs/9223372036854775808",
                 f"/api/studies/{Q}/weights?ensemble_id=9223372036854775808&aggregation=a&mode=b"):
        r = client.get(path)
        assert r.status_code == 422 and isinstance(r.json()["detail"], list), path


def test_names_are_escaped_in_pages(client):
    html = client.get("/studies/" + Q).text
    assert "<img" not in html and "<script>alert" not in html  # the name only appears escaped
    assert "&lt;script&gt;alert(1)&lt;img src=x onerror=alert(2)&gt;" in html
    assert client.get("/openapi.json").status_code == 200


def test_dashboard_never_writes(filled_db, tmp_path):
    db = filled_db.replace("sqlite:///", "")
    before = Path(db).read_bytes()
    c = TestClient(create_app(filled_db), base_url="http://localhost")
    c.get("/api/studies")
    c.get(f"/api/studies/{Q}/tables")
    assert Path(db).read_bytes() == before


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve(db_url):
    """``platform serve`` on a free port for the block; yields its base URL."""
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "wqe.cli", "serve", "--db", db_url, "--port", str(port)],
                              env=SUBPROCESS_ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 180  # the server's imports can take long on a busy machine
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                assert server.poll() is None and time.time() < deadline, "the dashboard server did not start"
                time.sleep(0.1)
        yield f"http://127.0.0.1:{port}"
    finally:
        server.terminate()
        server.wait(timeout=10)


needs_chromium = pytest.mark.skipif(not os.path.exists(CHROMIUM) and os.environ.get("CI") != "true",
                                    reason="Debian's chromium is not installed (CI installs it and runs this test)")


@needs_chromium
def test_real_browser(filled_db, tmp_path):
    from playwright.sync_api import sync_playwright

    with serve(filled_db) as base, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update"])
        page = browser.new_page(viewport={"width": 1400, "height": 2400}, accept_downloads=True)
        errors = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        dialogs = []
        page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
        # A Content-Security-Policy violation (an inline script, a third-party URL) is an error too.
        page.add_init_script("document.addEventListener('securitypolicyviolation', (e) => "
                             "console.error(`CSP violation: ${e.violatedDirective} ${e.blockedURI}`))")

        response = page.goto(base + "/")
        assert "script-src 'self'" in response.headers["content-security-policy"]  # the pages load under the CSP
        page.wait_for_selector("#studies tbody tr")
        assert page.locator("#studies tbody tr td a").first.inner_text() == NAME  # shown as text

        page.goto(f"{base}/studies/{Q}")
        page.wait_for_function("() => document.querySelectorAll('#curves-plot .scatterlayer .trace').length >= 4")
        page.wait_for_function("() => document.querySelectorAll('#weights-plot .scatterlayer .trace').length == 2")
        page.wait_for_function("() => document.querySelectorAll('.plots .barlayer .trace').length >= 2")
        bars = page.locator(".plots .barlayer .trace").count()
        assert bars == 2  # one bar trace per aggregation
        assert page.locator("#title").inner_text() == f"Study {NAME}"
        page.screenshot(path=str(tmp_path / "study.png"), full_page=True)

        with page.expect_download() as dl:
            page.click("#regret-csv")
        rows = list(csv.DictReader(open(dl.value.path())))
        stats = {f"{a}_{s}" for a in ("average", "softmax_tderror") for s in ("ci_low", "ci_high", "p_lowest")}
        assert [r["mode"] for r in rows] == ["online"] and set(rows[0]) == {"mode", "average", "softmax_tderror", *stats}
        assert sorted(float(rows[0][a]) for a in ("average", "softmax_tderror")) in ([0.0, 1.0], [0.0, 0.0])
        assert float(rows[0]["average_p_lowest"]) + float(rows[0]["softmax_tderror_p_lowest"]) == pytest.approx(1.0)
        # The heatmap has one column per aggregation, not one per bootstrap statistic; no best single, no
        # equivalence section.
        page.wait_for_function("() => document.querySelectorAll('#regret-groups-online .hm').length == 1")
        assert page.evaluate("() => document.querySelector('#regret-groups-online').data[0].x.length") == 2
        assert page.locator("#equivalence-section").is_hidden()

        page.click("#runs tbody tr a")
        page.wait_for_function("() => document.querySelectorAll('#returns-plot .scatterlayer .trace').length == 2")
        assert page.locator("#members tbody tr").count() == 2
        browser.close()
    assert errors == [] and dialogs == [], (errors, dialogs)
    out_dir = Path(os.environ.get("WQE_TEST_OUTPUT", "test-output"))
    out_dir.mkdir(exist_ok=True)
    shutil.copy(tmp_path / "study.png", out_dir / "study-page.png")


def test_run_and_runs_csv(client):
    runs = list(csv.DictReader(io.StringIO(client.get(f"/api/studies/{Q}/runs.csv").text)))
    assert len(runs) == 4 and {r["status"] for r in runs} == {"done"}
    pts = list(csv.DictReader(io.StringIO(client.get(f"/api/runs/{runs[0]['id']}/points.csv").text)))
    assert len(pts) == 4 and float(pts[-1]["w0"]) + float(pts[-1]["w1"]) == pytest.approx(1.0)
    assert int(pts[-1]["choices0"]) + int(pts[-1]["choices1"]) == 100


def test_version_cursor_changes_only_with_the_data(client, filled_db):
    v1 = client.get(f"/api/studies/{Q}/version").json()["version"]
    assert client.get(f"/api/studies/{Q}/version").json()["version"] == v1  # nothing changed
    writer = sessions(make_engine(filled_db))
    with writer() as s:
        run = s.scalars(select(Run)).first()
        s.add(TestPoint(run_id=run.id, idx=99, step=999, episode=99, ret=0.0, weights=[0.5, 0.5], choices=[1, 0],
                        mean_abs_td=[0.0, 0.0]))
        s.commit()
    try:
        assert client.get(f"/api/studies/{Q}/version").json()["version"] != v1
    finally:
        with writer() as s:
            s.delete(s.get(TestPoint, (run.id, 99)))
            s.commit()


# ------------------------------------------------------------------ empty, partial and random studies
# Results are written straight into the store (no training), so every number below is worked out by hand.
GROUPS_SPEC = """
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 2
steps = 300
test_interval = 1
metric_window = 2

[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8, observation_steps = 100 }
[members.groups]
g1 = [{ learning_rate = 1e-3, role = "good" }, { activation = "softmax", role = "bad" }]
g2 = [{}, { activation = "softmax" }]
"""
RANDOM_SPEC = """
envs = ["pendulum"]
aggregations = ["softmax_tderror", "average"]
modes = ["online"]
runs = 3
steps = 300
test_interval = 1
metric_window = 2

[members]
source = "random"
ensembles = 3
size = 2
seed = 3
"""
# partial: (group, aggregation) -> performance per replicate; None: pending; "running": training, one test point
PARTIAL = {("g1", "average"): [1.0, 3.0], ("g1", "softmax_tderror"): [5.0, 7.0], ("g2", "average"): [4.0, None],
           ("g2", "softmax_tderror"): ["running", None]}
# random: the hand-worked example of tests/test_analysis.py (3 ensembles x 3 replicates)
RANDOM = {("random-0", "softmax_tderror"): [10.0, 12.0, 14.0], ("random-1", "softmax_tderror"): [20.0, 22.0, 24.0],
          ("random-2", "softmax_tderror"): [30.0, 30.0, 30.0], ("random-0", "average"): [9.0, 10.0, 11.0],
          ("random-1", "average"): [17.0, 18.0, 19.0], ("random-2", "average"): [30.0, 30.0, 30.0]}


def fake_results(url, name, results):
    """Finish runs of study ``name`` as ``results`` says: a done run gets a step-0 test and one at the end."""
    from datetime import datetime, timezone

    now = datetime.now(timezone.utc)
    with sessions(make_engine(url))() as s:
        st = s.scalar(select(Study).where(Study.name == name))
        for run in s.scalars(select(Run).where(Run.study_id == st.id)):
            value = results.get((run.group_name, run.aggregation), [None] * 9)[run.replicate]
            if value is None:
                continue
            run.started_at, run.attempts, run.worker = now, 1, "test:1"
            s.add(TestPoint(run_id=run.id, idx=0, step=0, episode=0, ret=-1.0, weights=[0.5, 0.5], choices=[1, 1],
                            mean_abs_td=[0.1, 0.1]))
            if value == "running":
                run.status, run.progress_step = "running", 100
                continue
            # performance: mean of the last metric_window tests after step 0, i.e. this one test
            s.add(TestPoint(run_id=run.id, idx=1, step=300, episode=3, ret=value, weights=[0.25, 0.75],
                            choices=[50, 150], mean_abs_td=[0.1, 0.2]))
            run.status, run.progress_step, run.performance, run.finished_at = "done", 300, value, now
        s.commit()


@pytest.fixture(scope="module")
def states_db(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('states') / 'wqe.db'}"
    new_study(url, GROUPS_SPEC, "empty")
    new_study(url, GROUPS_SPEC, "partial")
    new_study(url, RANDOM_SPEC, "random")
    fake_results(url, "partial", PARTIAL)
    fake_results(url, "random", RANDOM)
    return url


@pytest.fixture(scope="module")
def states(states_db):
    return TestClient(create_app(states_db), base_url="http://localhost")


def test_empty_study_says_nothing_is_finished(states):
    d = states.get("/api/studies/empty").json()
    assert d["summary"]["runs"] == {"total": 8, "pending": 8, "running": 0, "done": 0, "failed": 0, "pruned": 0}
    assert d["summary"]["eta_seconds"] is None and d["summary"]["started_at"] is None
    assert [(c["group"], c["aggregation"], c["total"], c["done"], c["pending"]) for c in d["cells"]] == [
        ("g1", "average", 2, 0, 2), ("g1", "softmax_tderror", 2, 0, 2), ("g2", "average", 2, 0, 2),
        ("g2", "softmax_tderror", 2, 0, 2)]
    t = states.get("/api/studies/empty/tables").json()
    assert t["final"] == [] and t["paired"] == [] and t["regret_groups"] == []
    stats = [f"{a}_{s}" for a in ("average", "softmax_tderror") for s in ("ci_low", "ci_high", "p_lowest")]
    assert t["regret"] == [{"mode": "online", "average": None, "softmax_tderror": None,
                            **dict.fromkeys(stats)}]  # unknown, not 0
    assert t["columns"]["regret_groups"] == ["env", "group", "mode", "average", "softmax_tderror", *stats]
    assert t["equivalence"] == []
    assert all(c["runs"] == 0 and c["step"] == [] for c in states.get("/api/studies/empty/curves").json())
    ens = d["ensembles"][0]["id"]
    w = states.get("/api/studies/empty/weights", params={"ensemble_id": ens, "aggregation": "average",
                                                          "mode": "online"}).json()
    assert w["runs"] == 0 and w["step"] == [] and w["weights"] == [[], []]
    p = states.get("/api/studies/empty/pairs", params={"a": "average", "b": "softmax_tderror", "env": "pendulum",
                                                        "mode": "online"}).json()
    assert p["n"] == 0 and p["points"] == [] and p["mean_diff"] is None and p["ci_diff"] == [None, None]
    assert states.get("/api/studies/empty/tables/final.csv").text.strip() == ",".join(T.FINAL_COLUMNS)
    run = states.get("/api/studies/empty/runs", params={"status": "pending"}).json()[0]
    pts = states.get(f"/api/runs/{run['id']}/points").json()
    assert pts["status"] == "pending" and pts["tests"] == [] and pts["episodes"] == []


def test_partial_study_says_which_cells_have_how_many_runs(states):
    d = states.get("/api/studies/partial").json()
    assert d["summary"]["runs"] == {"total": 8, "pending": 2, "running": 1, "done": 5, "failed": 0, "pruned": 0}
    cells = {(c["group"], c["aggregation"]): (c["done"], c["running"], c["pending"], c["total"]) for c in d["cells"]}
    assert cells == {("g1", "average"): (2, 0, 0, 2), ("g1", "softmax_tderror"): (2, 0, 0, 2),
                     ("g2", "average"): (1, 0, 1, 2), ("g2", "softmax_tderror"): (0, 1, 1, 2)}
    t = states.get("/api/studies/partial/tables").json()
    final = {(r["group"], r["aggregation"]): r for r in t["final"]}
    # g1 average [1, 3]: mean 2, sd sqrt(2), half t(0.975, 1) * sqrt(2) / sqrt(2) = 12.706205
    assert final[("g1", "average")]["mean"] == 2.0 and final[("g1", "average")]["ci_high"] == pytest.approx(14.706205)
    assert final[("g2", "average")]["n"] == 1 and final[("g2", "average")]["ci_low"] is None
    assert ("g2", "softmax_tderror") not in final  # no finished run
    # Eq. 11 in g1: max 6 (softmax_tderror), min 2 (average): average |(6 - 2) / (6 - 2)| = 1; g2 lacks one
    # The bootstrap: g1's resampled means are average 1, 2 or 3 and softmax_tderror 5, 6 or 7, so every replicate
    # ranks them as the runs do: intervals [1, 1] and [0, 0], softmax_tderror lowest in all of them.
    g1 = {"average_ci_low": 1.0, "average_ci_high": 1.0, "average_p_lowest": 0.0, "softmax_tderror_ci_low": 0.0,
          "softmax_tderror_ci_high": 0.0, "softmax_tderror_p_lowest": 1.0}
    assert t["regret_groups"] == [
        {"env": "pendulum", "group": "g1", "mode": "online", "average": 1.0, "softmax_tderror": 0.0, **g1},
        {"env": "pendulum", "group": "g2", "mode": "online", "average": None, "softmax_tderror": None,
         **dict.fromkeys(g1)}]
    assert t["regret"] == [{"mode": "online", "average": 1.0, "softmax_tderror": 0.0, **g1}]
    # paired by run (inline groups): g1's seeds 0 and 1: 1 - 5 = -4, 3 - 7 = -4
    assert [(r["unit"], r["n"], r["mean_diff"], r["ci_low"], r["ci_high"]) for r in t["paired"]] == [
        ("run", 2, -4.0, -4.0, -4.0)]
    curves = {(c["group"], c["aggregation"]): c["runs"] for c in states.get("/api/studies/partial/curves").json()}
    assert curves == {("g1", "average"): 2, ("g1", "softmax_tderror"): 2, ("g2", "average"): 1,
                      ("g2", "softmax_tderror"): 1}  # the running run's first test counts
    rows = list(csv.DictReader(io.StringIO(states.get("/api/studies/partial/tables/regret_groups.csv").text)))
    assert rows == [{"env": "pendulum", "group": "g1", "mode": "online", "average": "1.0", "softmax_tderror": "0.0",
                     **{k: str(v) for k, v in g1.items()}},
                    {"env": "pendulum", "group": "g2", "mode": "online", "average": "", "softmax_tderror": "",
                     **dict.fromkeys(g1, "")}]


def test_pairs_endpoint_is_the_paired_table(states, client):
    """The chart's pairs and the table's row are one definition: same unit, n, means and CI, for every row."""
    checked = 0
    for c, name in ((states, "random"), (states, "partial"), (client, NAME)):
        q = __import__("urllib.parse").parse.quote(name, safe="")
        for row in c.get(f"/api/studies/{q}/tables").json()["paired"]:
            p = c.get(f"/api/studies/{q}/pairs", params={k: row[k] for k in ("a", "b", "env", "mode")}).json()
            assert (p["unit"], p["n"]) == (row["unit"], row["n"])
            assert [p["mean_a"], p["mean_b"], p["mean_diff"], *p["ci_diff"]] == pytest.approx(
                [row["mean_a"], row["mean_b"], row["mean_diff"], row["ci_low"], row["ci_high"]])
            assert p["p_value"] == pytest.approx(row["p_value"], nan_ok=True)
            assert len(p["points"]) == p["n"]
            checked += 1
    assert checked == 3


def test_random_study_pairs_by_ensemble_hand_computed(states):
    p = states.get("/api/studies/random/pairs", params={"a": "softmax_tderror", "b": "average", "env": "pendulum",
                                                         "mode": "online"}).json()
    # per ensemble (3 replicates averaged): a 12, 22, 30; b 10, 18, 30; d = [2, 4, 0]: mean 2, sd 2,
    # half t(0.975, 2) * 2 / sqrt(3) = 4.968276
    assert p["unit"] == "ensemble" and p["n"] == 3
    assert [(x["group"], x["replicate"], x["runs"], x["a"], x["b"]) for x in p["points"]] == [
        ("random-0", None, 3, 12.0, 10.0), ("random-1", None, 3, 22.0, 18.0), ("random-2", None, 3, 30.0, 30.0)]
    assert p["mean_diff"] == pytest.approx(2.0) and p["ci_diff"] == pytest.approx([-2.968276, 6.968276], abs=1e-5)
    # t = 2 / (2 / sqrt 3) = sqrt 3 on 2 df, whose tail is closed-form: P(T > t) = (1 - t / sqrt(t^2 + 2)) / 2,
    # so p = 1 - sqrt(3 / 5) = 0.225403
    assert p["p_value"] == pytest.approx(1 - (3 / 5) ** 0.5, abs=1e-9)
    assert p["mean_a"] == pytest.approx(64 / 3) and p["mean_b"] == pytest.approx(58 / 3)
    (row,) = states.get("/api/studies/random/tables").json()["paired"]
    assert (row["unit"], row["n"]) == ("ensemble", 3)  # not 9 runs: replicates of one ensemble are one unit
    reg = {r["group"]: r for r in states.get("/api/studies/random/tables").json()["regret_groups"]}
    # random-0: max 12, min 10 -> average 1, softmax_tderror 0; random-2 ties -> 0, 0
    assert (reg["random-0"]["average"], reg["random-0"]["softmax_tderror"]) == (1.0, 0.0)
    assert (reg["random-2"]["average"], reg["random-2"]["softmax_tderror"]) == (0.0, 0.0)


@needs_chromium
def test_browser_says_what_is_missing(states_db, tmp_path):
    from playwright.sync_api import sync_playwright

    with sessions(make_engine(states_db))() as s:
        pending = s.scalar(select(Run.id).where(Run.status == "pending").order_by(Run.id))
    with serve(states_db) as base, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update"])
        page = browser.new_page(viewport={"width": 1400, "height": 2400})
        errors = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))

        def note(id_):
            page.wait_for_selector(f"#{id_}-note:not([hidden])")
            return page.locator(f"#{id_}-note").inner_text()

        page.goto(f"{base}/studies/empty")
        assert "No finished runs yet; 0 of 8 done (8 pending)." in note("final-plots")
        assert page.locator("#final-plots").is_hidden() and page.locator(".plots .barlayer").count() == 0
        assert "No finished runs yet; 0 of 8 done (8 pending)." in note("regret")
        assert "No finished runs yet" in note("regret-groups-plots")
        assert "No test points yet on pendulum; 0 of 8 runs done (8 pending)." in note("curves-plot")
        assert "No test points yet for pendulum · g1 · softmax_tderror · online; 0 of 2 runs done (2 pending)." \
            in note("w-plots")
        assert "No pairs yet for average vs softmax_tderror on pendulum · online: average 0 of 4 runs done" \
            in note("pairs-plot")
        page.screenshot(path=str(tmp_path / "empty.png"), full_page=True)

        page.goto(f"{base}/studies/partial")
        text = note("final-plots")
        assert "Partly done: 2 of 4 cells have all their runs" in text
        assert "pendulum · g2 · average · online: 1 of 2 runs done (1 pending)" in text
        assert "pendulum · g2 · softmax_tderror · online: 0 of 2 runs done (1 running, 1 pending)" in text
        page.wait_for_function("() => document.querySelectorAll('.plots .barlayer .trace').length == 2")
        assert "pendulum · g2 · online" in note("regret-groups-plots")
        page.wait_for_function("() => document.querySelectorAll('#regret-groups-online .hm').length == 1")
        assert "Sums over the 1 of 2 env × group × mode cells" in note("regret")
        page.screenshot(path=str(tmp_path / "partial.png"), full_page=True)

        page.goto(f"{base}/studies/random")  # the pairs chart's text carries the row's p (hand-worked above)
        page.wait_for_function("() => document.getElementById('pairs-text').textContent.includes('p = ')")
        assert "paired difference softmax_tderror - average: 2.0 [-3.0, 7.0], paired t-test p = 0.2254" \
            in page.locator("#pairs-text").inner_text()

        page.goto(f"{base}/runs/{pending}")
        assert "No training episodes or test points yet: the run is pending" in note("returns-plot")
        assert "No test points yet: the run is pending" in note("w-plots")
        browser.close()
    assert errors == [], errors
    out_dir = Path(os.environ.get("WQE_TEST_OUTPUT", "test-output"))
    out_dir.mkdir(exist_ok=True)
    for f in ("empty", "partial"):
        shutil.copy(tmp_path / f"{f}.png", out_dir / f"study-{f}.png")
