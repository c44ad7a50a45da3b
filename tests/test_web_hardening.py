"""Issue 29's dashboard and export hardening: CSV cells a spreadsheet would run are neutralised in every CSV
(the dashboard's downloads, ``study export``, ``study report``); the long CSVs are streamed and the tables cached
by the study's version cursor; heavy requests are bounded; only allowed Host names are answered; security headers
on every response and no CDN page; the report's Markdown escapes what a study names."""

import contextlib
import csv
import http.client
import io
import json
import re
import socket
import subprocess
import sys
import time
import urllib.parse

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from wqe.analysis import exports
from wqe.store.engine import make_engine, sessions
from wqe.store.models import Run, TestPoint
from wqe.web.app import create_app

from helpers import SUBPROCESS_ENV, new_study

GROUP = '=HYPERLINK("http://evil.example/?x","click")'
ERROR = "-2+3+cmd|' /C calc'!A0"
NAME = "<script>alert(1)<\\script>|@SUM(1+1)"  # a study name has no '/'
DESCRIPTION = "<img src=x onerror=alert(2)>\n# injected | heading\n| a | b |"
SPEC = f"""
description = {json.dumps(DESCRIPTION)}
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 2
steps = 200
test_interval = 1
metric_window = 2

[members]
source = "inline"
defaults = {{ hidden1 = 4, hidden2 = 4, observation_steps = 50 }}
[members.groups]
'{GROUP}' = [{{ role = "good" }}, {{ activation = "softmax", role = "bad" }}]
'@other|<b>' = [{{}}, {{}}]
"""
Q = urllib.parse.quote(NAME, safe="")
LOCAL = "http://localhost"


@pytest.fixture(scope="module")
def hostile_db(tmp_path_factory):
    """A trained study whose name, description and group names are hostile, one of its runs failed with a
    hostile error (set by hand: no task fails that way on its own)."""
    from wqe.study.worker import work

    url = f"sqlite:///{tmp_path_factory.mktemp('hostile') / 'wqe.db'}"
    new_study(url, SPEC, NAME)
    work(url)
    with sessions(make_engine(url))() as s:
        run = s.scalars(select(Run).order_by(Run.id.desc())).first()
        run.status, run.error = "failed", ERROR
        s.commit()
    return url


@pytest.fixture()
def copy_db(hostile_db, tmp_path):
    """A copy of the hostile database that a test may change."""
    import sqlite3

    # SQLite's backup, not a file copy: the study may still be in the write-ahead log.
    with sqlite3.connect(hostile_db.removeprefix("sqlite:///")) as src, sqlite3.connect(tmp_path / "copy.db") as dst:
        src.backup(dst)
    return f"sqlite:///{tmp_path / 'copy.db'}"


def rows_of(text):
    return list(csv.DictReader(io.StringIO(text)))


# ------------------------------------------------------------------------------------------- item 6: CSV cells
def test_csv_cell_neutralises_formulas_and_keeps_numbers():
    cell = exports.csv_cell
    for hostile in ("=1+1", "+1+1", "-1+cmd", "@SUM(A1)", "\t=1", "\r=1", "\uff1d1+1", "\uff0b1", "\uff0d1",
                    "\uff20SUM(A1)", "-", "=", "-2+3"):
        assert cell(hostile) == "'" + hostile
    for harmless in ("online", "a=b", " =1", "", "'=1", "[x]"):
        assert cell(harmless) == harmless
    # numbers stay numbers, as numbers and as numeric text; non-finite numbers and None are empty cells
    assert cell(-3.5) == -3.5 and cell(-3) == -3 and cell(True) is True
    assert cell("-3.5") == "-3.5" and cell("+2") == "+2" and cell("-1e-05") == "-1e-05" and cell("-.5") == "-.5"
    assert cell(float("nan")) == "" and cell(float("-inf")) == "" and cell(None) == ""
    buf = io.StringIO()
    exports.write_csv(buf, ["g", "x", "y"], [{"g": "=A1", "x": -3.5, "y": None}, {"g": "ok", "x": 2}])
    assert buf.getvalue() == "g,x,y\r\n'=A1,-3.5,\r\nok,2,\r\n"


def test_csv_chunks_join_to_the_whole():
    rows = [{"a": i, "b": f"-{i}x"} for i in range(7)]
    chunks = list(exports.csv_chunks(["a", "b"], rows, chunk_rows=3))
    assert len(chunks) == 3 and "".join(chunks) == "".join(exports.csv_chunks(["a", "b"], rows, chunk_rows=100))


def _check_final(text, reference):
    """The final table's CSV: group cells neutralised, the numbers equal to the computed table's."""
    got = rows_of(text)
    assert len(got) == len(reference) and len(got) > 0
    assert {r["group"] for r in got} == {"'" + r["group"] if r["group"][0] in "=@" else r["group"]
                                         for r in reference}
    assert "'" + GROUP in {r["group"] for r in got}
    for g, ref in zip(got, reference):
        assert float(g["mean"]) == ref["mean"] and int(g["n"]) == ref["n"]
    # pendulum returns are negative: negative numbers are written as numbers, never quoted
    means = [line.split(",")[-3] for line in text.splitlines()[1:]]
    assert means and all(m.startswith("-") and float(m) < 0 for m in means)


def test_hostile_cells_are_neutralised_in_every_csv(hostile_db, tmp_path):
    with sessions(make_engine(hostile_db, read_only=True))() as s:
        from wqe.study.queue import get_study

        study = get_study(s, NAME)
        _, final = exports.export_table(s, study, "final")

    # study export (the CLI)
    out = tmp_path / "final.csv"
    proc = subprocess.run([sys.executable, "-m", "wqe.cli", "study", "export", NAME, "--table", "final", "--out",
                           str(out), "--db", hostile_db], check=False, env=SUBPROCESS_ENV, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    _check_final(out.read_text(), final)

    # the dashboard's downloads
    client = TestClient(create_app(hostile_db), base_url=LOCAL)
    _check_final(client.get(f"/api/studies/{Q}/tables/final.csv").text, final)
    runs = rows_of(client.get(f"/api/studies/{Q}/runs.csv").text)
    assert {r["error"] for r in runs if r["status"] == "failed"} == {"'" + ERROR}
    assert "'" + GROUP in {r["group"] for r in runs} and "'@other|<b>" in {r["group"] for r in runs}
    assert all(float(r["performance"]) < 0 for r in runs if r["status"] == "done")
    weights = rows_of(client.get(f"/api/studies/{Q}/tables/weights.csv").text)
    assert {r["group"] for r in weights} == {"'" + GROUP, "'@other|<b>"}
    assert all(0.0 <= float(r["weight"]) <= 1.0 for r in weights)

    # the report's CSVs
    from wqe.report import write_report

    with sessions(make_engine(hostile_db, read_only=True))() as s:
        write_report(s, get_study(s, NAME), tmp_path / "rep")
    _check_final((tmp_path / "rep" / "tables" / "final.csv").read_text(), final)


# ----------------------------------------------------------------------------------- item 7: heavy routes
@pytest.mark.parametrize("table", ["weights", "curves"])
def test_long_csvs_are_streamed_and_equal_the_whole_build(hostile_db, monkeypatch, table):
    with sessions(make_engine(hostile_db, read_only=True))() as s:
        from wqe.study.queue import get_study

        cols, rows = exports.export_table(s, get_study(s, NAME), table)
    whole = io.StringIO(newline="")
    exports.write_csv(whole, cols, rows)
    # The streamed route never loads the study's records whole (the non-streamed build does).
    monkeypatch.setattr(exports, "load_study", lambda *a, **k: pytest.fail("the whole study was loaded"))
    client = TestClient(create_app(hostile_db), base_url=LOCAL)
    with client.stream("GET", f"/api/studies/{Q}/tables/{table}.csv") as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
        body = b"".join(r.iter_bytes())
    assert body == whole.getvalue().encode() and len(rows) > 10


@pytest.mark.parametrize("backend", ["sqlite_url", "pg_url"])
def test_streamed_rows_in_small_chunks_on_both_stores(backend, request):
    # Points inserted by hand (3 runs x 4 points x 2 members) and read 3 rows at a time: several of yield_per's
    # batches (a server-side cursor on PostgreSQL), the same rows in the same order as the whole build.
    from wqe.study.queue import get_study

    url = request.getfixturevalue(backend)
    new_study(url, SPEC.replace("runs = 2", "runs = 1"), "chunks")
    with sessions(make_engine(url))() as s:
        runs = s.scalars(select(Run).order_by(Run.id)).all()[:3]
        for k, run in enumerate(runs):
            run.status = "done"
            s.add_all(TestPoint(run_id=run.id, idx=i, step=10 * i, episode=i, ret=-100.0 - i - k,
                                weights=[0.25 + 0.125 * (i % 2), 0.75 - 0.125 * (i % 2)], choices=[i, 10 - i],
                                mean_abs_td=[1.5, -0.0]) for i in range(4))
        s.commit()
    with sessions(make_engine(url, read_only=True))() as s:
        study = get_study(s, "chunks")
        for table in exports.STREAMED:
            cols, whole = exports.export_table(s, study, table)
            streamed = list(exports.streamed_rows(s, study, table, chunk=3))
            assert streamed == whole and len(whole) >= (24 if table == "weights" else 12)
            assert "".join(exports.csv_chunks(cols, streamed, chunk_rows=5)) == \
                "".join(exports.csv_chunks(cols, whole, chunk_rows=10**6))


def test_tables_are_computed_once_per_version(copy_db, monkeypatch):
    calls = []
    real = exports.study_tables
    monkeypatch.setattr(exports, "study_tables", lambda *a, **k: calls.append(1) or real(*a, **k))
    client = TestClient(create_app(copy_db), base_url=LOCAL)
    first = client.get(f"/api/studies/{Q}/tables").json()
    assert client.get(f"/api/studies/{Q}/tables").json() == first and len(calls) == 1  # nothing changed: cached
    writer = sessions(make_engine(copy_db))
    with writer() as s:  # a done run goes back to the queue ...
        run = s.scalars(select(Run).where(Run.status == "done").order_by(Run.id)).first()
        run.status, run_id = "pending", run.id
        s.commit()
    requeued = client.get(f"/api/studies/{Q}/tables").json()
    assert len(calls) == 2 and sum(r["n"] for r in requeued["final"]) == sum(r["n"] for r in first["final"]) - 1
    with writer() as s:  # ... and finishes again, with one more test point
        run = s.get(Run, run_id)
        run.status = "done"
        last = s.scalars(select(TestPoint).where(TestPoint.run_id == run_id).order_by(TestPoint.idx.desc())).first()
        s.add(TestPoint(run_id=run_id, idx=last.idx + 1, step=last.step + 1, episode=last.episode + 1, ret=-1.0,
                        weights=last.weights, choices=last.choices, mean_abs_td=last.mean_abs_td))
        s.commit()
    client.get(f"/api/studies/{Q}/tables")
    client.get(f"/api/studies/{Q}/tables")
    assert len(calls) == 3


def test_busy_heavy_routes_get_503_with_retry_after(hostile_db):
    app = create_app(hostile_db, heavy_limit=1)
    client = TestClient(app, base_url=LOCAL)
    heavy = [f"/api/studies/{Q}/tables", f"/api/studies/{Q}/tables/weights.csv", f"/api/studies/{Q}/runs.csv"]
    for path in heavy * 2:  # one at a time: each releases its slot when done, streamed or not
        assert client.get(path).status_code == 200, path
    assert app.state.heavy.slots.acquire(blocking=False)  # another request holds the one slot
    try:
        for path in heavy:
            r = client.get(path)
            assert r.status_code == 503 and int(r.headers["retry-after"]) > 0 and "busy" in r.json()["detail"]
        assert client.get(f"/api/studies/{Q}").status_code == 200  # light routes are not bounded
    finally:
        app.state.heavy.slots.release()
    assert client.get(heavy[0]).status_code == 200


def test_a_streamed_csv_holds_its_slot_until_sent(hostile_db):
    # Driven as raw ASGI: while the body is being sent, the one slot is taken (a second request would get a 503).
    import asyncio

    app = create_app(hostile_db, heavy_limit=1)
    path = f"/api/studies/{Q}/tables/weights.csv"
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET", "scheme": "http",
             "path": urllib.parse.unquote(path), "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"host", b"localhost")], "client": ("127.0.0.1", 1), "server": ("localhost", 80)}
    held, body = [], []

    async def main():
        done, requested = asyncio.Event(), []

        async def receive():
            if not requested:
                requested.append(1)
                return {"type": "http.request", "body": b"", "more_body": False}
            await done.wait()  # the client stays until the response is complete
            return {"type": "http.disconnect"}

        async def send(message):
            if message["type"] != "http.response.body":
                return
            body.append(message.get("body", b""))
            if message.get("more_body"):
                free = app.state.heavy.slots.acquire(blocking=False)
                held.append(not free)
                if free:
                    app.state.heavy.slots.release()
            else:
                done.set()

        await app(scope, receive, send)

    asyncio.run(main())
    assert held and all(held) and b"".join(body).startswith(b"run_id,")
    assert app.state.heavy.slots.acquire(blocking=False)  # and released once sent


# ------------------------------------------------------------------------------------------ item 8: Host
@pytest.mark.parametrize("base,status", [
    ("http://evil.example", 400), ("http://evil.example:8000", 400), ("http://localhost.evil.example", 400),
    ("http://testserver", 400), ("http://localhost:8000", 200), ("http://127.0.0.1", 200),
    ("http://127.0.0.1:8000", 200), ("http://[::1]:8000", 200), ("http://LOCALHOST", 200)])
def test_only_loopback_hosts_by_default(hostile_db, base, status):
    client = TestClient(create_app(hostile_db), base_url=base)
    for path in ("/", "/api/studies", f"/api/studies/{Q}/runs.csv"):
        assert client.get(path).status_code == status, (base, path)


def test_allowed_hosts_are_answered(hostile_db):
    app = create_app(hostile_db, allowed_hosts=["dash.example", "10.0.0.5:8000", "0.0.0.0"])
    for base, status in (("http://dash.example:8000", 200), ("http://10.0.0.5", 200), ("http://localhost", 200),
                         ("http://evil.example", 400), ("http://0.0.0.0:8000", 400)):
        assert TestClient(app, base_url=base).get("/api/studies").status_code == status, base


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serving(db_url, *args, env=None):
    """``platform serve`` with extra arguments on a free port; yields (port, process)."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "wqe.cli", "serve", "--db", db_url, "--port", str(port), *args],
                            env={**SUBPROCESS_ENV, **(env or {})}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.time() + 180
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                assert proc.poll() is None and time.time() < deadline, "the dashboard server did not start"
                time.sleep(0.1)
        yield port, proc
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _status(port, host):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    conn.request("GET", "/api/studies", headers={"Host": host})
    status = conn.getresponse().status
    conn.close()
    return status


def test_serve_allowed_host_options(hostile_db):
    with serving(hostile_db, "--allowed-host", "dash.example", "--allowed-host", "b.example",
                 env={"WQE_ALLOWED_HOSTS": "c.example, d.example"}) as (port, proc):
        for host, status in (("dash.example", 200), ("b.example:80", 200), ("c.example", 200), ("d.example", 200),
                             (f"localhost:{port}", 200), (f"127.0.0.1:{port}", 200), ("evil.example", 400)):
            assert _status(port, host) == status, host
        proc.terminate()
        assert "warning" not in proc.communicate(timeout=10)[1]  # loopback: no warning


def test_serve_warns_off_loopback(hostile_db):
    # Every interface, as docker compose serves it behind a 127.0.0.1 port mapping: localhost still works.
    with serving(hostile_db, "--host", "0.0.0.0") as (port, proc):
        assert _status(port, f"localhost:{port}") == 200 and _status(port, "evil.example") == 400
        proc.terminate()
        err = proc.communicate(timeout=10)[1]
    assert "warning: serving on 0.0.0.0, not loopback" in err


# ---------------------------------------------------------------------------------- item 9: headers, docs
def test_security_headers_everywhere_and_no_cdn_docs(hostile_db):
    client = TestClient(create_app(hostile_db), base_url=LOCAL)
    paths = ["/", f"/studies/{Q}", "/api/studies", f"/api/studies/{Q}/tables/final.csv", "/static/app.js",
             "/plotly.min.js", "/api/studies/nope", "/openapi.json"]
    responses = [client.get(p) for p in paths] + [TestClient(create_app(hostile_db)).get("/")]  # and a 400
    for r in responses:
        h = r.headers
        assert h["x-content-type-options"] == "nosniff" and h["x-frame-options"] == "DENY", r.url
        assert h["referrer-policy"] == "no-referrer", r.url
        csp = h["content-security-policy"]
        assert "frame-ancestors 'none'" in csp and "script-src 'self';" in csp and "default-src 'self'" in csp
        assert "http" not in csp and "unsafe-eval" not in csp
    assert [r.status_code for r in responses] == [200] * 6 + [404, 200, 400]
    for page in ("/docs", "/redoc", "/docs/oauth2-redirect"):
        r = client.get(page)
        assert r.status_code == 404 or not re.search(r"https?://", r.text), page
    for page in ("/", f"/studies/{Q}", "/runs/1"):  # no inline script for the CSP to block, no external URL
        html = client.get(page).text
        assert not re.search(r"<script(?![^>]*\ssrc=)", html) and not re.search(r"(src|href)=\"https?:", html)


# ---------------------------------------------------------------------------------------- item 10: report
def _cells(line):
    """The cells of a Markdown table row: split on the pipes that no backslash escapes."""
    return re.split(r"(?<!\\)\|", line.strip())[1:-1]


def test_report_markdown_escapes_what_a_study_names(hostile_db, tmp_path):
    from wqe.report import write_report
    from wqe.study.queue import get_study

    with sessions(make_engine(hostile_db, read_only=True))() as s:
        write_report(s, get_study(s, NAME), tmp_path / "rep")
    readme = (tmp_path / "rep" / "README.md").read_text()
    for raw in ("<script", "<img", "<b>"):
        assert raw not in readme
    assert "&lt;script&gt;" in readme and "&lt;b&gt;" in readme
    headings = [line for line in readme.splitlines() if line.startswith("#")]
    assert headings[0] == "# Study &lt;script&gt;alert(1)&lt;\\\\script&gt;|@SUM(1+1)"
    assert not any("injected" in h for h in headings)  # the description's line breaks start no heading
    for md in [readme, *(p.read_text() for p in (tmp_path / "rep" / "tables").glob("*.md"))]:
        table, width = False, None
        for line in md.splitlines():
            if line.startswith("|"):
                if not table:
                    table, width = True, len(_cells(line))
                assert len(_cells(line)) == width, line
            else:
                table = False
    final = (tmp_path / "rep" / "tables" / "final.md").read_text()
    assert "| @other\\|&lt;b&gt; |" in final and f"| {GROUP} |" in final
