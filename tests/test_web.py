"""The dashboard's API against a database filled by a tiny real study, and its pages in a real browser."""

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

from wqe.analysis import tables as T
from wqe.store.engine import make_engine, sessions
from wqe.store.models import Run, Study, TestPoint
from wqe.study.worker import work
from wqe.web.app import create_app, downsample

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
    return TestClient(create_app(filled_db))


def test_studies_and_study_detail(client):
    studies = client.get("/api/studies").json()
    assert [s["name"] for s in studies] == [NAME]
    assert studies[0]["runs"] == {"total": 4, "pending": 0, "running": 0, "done": 4, "failed": 0}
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
                 f"/api/studies/{Q}/tables/nope.csv", f"/api/studies/{Q}/weights?ensemble_id=999&aggregation=a&mode=b"):
        assert client.get(path).status_code == 404, path
    for path in ("/api/runs/abc", "/api/runs/1/points?after_test=-5", f"/api/studies/{Q}/curves?max_points=0",
                 f"/api/studies/{Q}/runs?status=weird",
                 # beyond a 64-bit database integer (hypothesis found these gave a driver overflow, a 500)
                 "/api/runs/1/points?after_test=9223372036854775808", "/api/runs/9223372036854775808",
                 f"/api/studies/{Q}/weights?ensemble_id=9223372036854775808&aggregation=a&mode=b"):
        assert client.get(path).status_code == 422, path


def test_names_are_escaped_in_pages(client):
    html = client.get("/studies/" + Q).text
    assert "<img" not in html and "<script>alert" not in html  # the name only appears escaped
    assert "&lt;script&gt;alert(1)&lt;img src=x onerror=alert(2)&gt;" in html
    assert client.get("/openapi.json").status_code == 200


def test_dashboard_never_writes(filled_db, tmp_path):
    db = filled_db.replace("sqlite:///", "")
    before = Path(db).read_bytes()
    c = TestClient(create_app(filled_db))
    c.get("/api/studies")
    c.get(f"/api/studies/{Q}/tables")
    assert Path(db).read_bytes() == before


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not os.path.exists(CHROMIUM) and os.environ.get("CI") != "true",
                    reason="Debian's chromium is not installed (CI installs it and runs this test)")
def test_real_browser(filled_db, tmp_path):
    from playwright.sync_api import sync_playwright

    port = _free_port()
    env = SUBPROCESS_ENV
    server = subprocess.Popen([sys.executable, "-m", "wqe.cli", "serve", "--db", filled_db, "--port", str(port)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 180  # the server's imports can take long on a busy machine
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                assert server.poll() is None and time.time() < deadline, "the dashboard server did not start"
                time.sleep(0.1)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update"])
            page = browser.new_page(viewport={"width": 1400, "height": 2400}, accept_downloads=True)
            errors = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            dialogs = []
            page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))

            page.goto(base + "/")
            page.wait_for_selector("#studies tbody tr")
            assert page.locator("#studies tbody tr td a").first.inner_text() == NAME  # shown as text

            page.goto(f"{base}/studies/{Q}")
            page.wait_for_function("document.querySelectorAll('#curves-plot .scatterlayer .trace').length >= 4")
            page.wait_for_function("document.querySelectorAll('#weights-plot .scatterlayer .trace').length == 2")
            page.wait_for_function("document.querySelectorAll('.plots .barlayer .trace').length >= 2")
            bars = page.locator(".plots .barlayer .trace").count()
            assert bars == 2  # one bar trace per aggregation
            assert page.locator("#title").inner_text() == f"Study {NAME}"
            page.screenshot(path=str(tmp_path / "study.png"), full_page=True)

            with page.expect_download() as dl:
                page.click("#regret-csv")
            rows = list(csv.DictReader(open(dl.value.path())))
            assert [r["mode"] for r in rows] == ["online"] and set(rows[0]) == {"mode", "average", "softmax_tderror"}
            assert sorted(float(rows[0][a]) for a in ("average", "softmax_tderror")) in ([0.0, 1.0], [0.0, 0.0])

            page.click("#runs tbody tr a")
            page.wait_for_function("document.querySelectorAll('#returns-plot .scatterlayer .trace').length == 2")
            assert page.locator("#members tbody tr").count() == 2
            browser.close()
        assert errors == [] and dialogs == [], (errors, dialogs)
        out_dir = Path(os.environ.get("WQE_TEST_OUTPUT", "test-output"))
        out_dir.mkdir(exist_ok=True)
        shutil.copy(tmp_path / "study.png", out_dir / "study-page.png")
    finally:
        server.terminate()
        server.wait(timeout=10)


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
