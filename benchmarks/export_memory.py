"""Memory of a paper-size ``weights.csv`` export: the whole build (the study's records loaded, every row built,
the CSV text held whole, as the dashboard did before issue 29) against the stream the dashboard now serves
(points read from the store in chunks, CSV written a chunk at a time), measured side by side in one run.

Usage: python benchmarks/export_memory.py [--runs 40] [--points 1000] [--db sqlite:///PATH]

Builds (once, or reuses at ``--db``) a SQLite study of ``runs`` done runs of 5 members with ``points`` test
points each: runs x points x 5 rows of ``weights.csv`` (200,000 by default). Each way is measured in a fresh
subprocess: tracemalloc's peak of Python allocations while it makes the whole CSV, and the process's peak RSS
growth. Prints both, the ratio old/new, and checks that both made the same bytes (their SHA-256).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

SPEC = """
description = "export memory benchmark"
envs = ["pendulum"]
aggregations = ["softmax_tderror"]
modes = ["online"]
runs = {runs}
steps = 1000
[members]
source = "inline"
defaults = {{ hidden1 = 4, hidden2 = 4 }}
[members.groups]
five = [{{}}, {{}}, {{}}, {{}}, {{}}]
"""

MEASURE = r"""
import hashlib, io, json, resource, sys, tracemalloc
from wqe.analysis import exports
from wqe.store.engine import make_engine, sessions
from wqe.study.queue import get_study

url, way = sys.argv[1], sys.argv[2]
factory = sessions(make_engine(url, read_only=True))
with factory() as s:  # imports and the first query before measuring
    study = get_study(s, "bench")
    exports.table_columns(exports.StoredSpec.of(study), "weights")
digest, size = hashlib.sha256(), 0
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
tracemalloc.start()
with factory() as s:
    study = get_study(s, "bench")
    if way == "whole":  # before: records loaded, rows built, the CSV text whole in memory
        cols, rows = exports.export_table(s, study, "weights")
        buf = io.StringIO()
        exports.write_csv(buf, cols, rows)
        chunks = [buf.getvalue()]
    else:  # now: the dashboard's stream
        cols = exports.table_columns(exports.StoredSpec.of(study), "weights")
        chunks = exports.csv_chunks(cols, exports.streamed_rows(s, study, "weights"))
    for c in chunks:
        b = c.encode()
        digest.update(b)
        size += len(b)
    del chunks
peak = tracemalloc.get_traced_memory()[1]
tracemalloc.stop()
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0
print(json.dumps({"peak": peak, "rss_kib": rss, "sha": digest.hexdigest(), "bytes": size}))
"""


def build(url: str, runs: int, points: int) -> None:
    """A study of ``runs`` done runs, each with ``points`` test points of 5 members (inserted directly)."""
    from sqlalchemy import insert, select

    from wqe.store.engine import make_engine, sessions, upgrade
    from wqe.store.models import Run, TestPoint
    from wqe.study.create import create_study
    from wqe.study.spec import parse_spec

    engine = make_engine(url)
    upgrade(engine)
    text = SPEC.format(runs=runs)
    with sessions(engine)() as s:
        study_id = create_study(s, "bench", "bench", text, parse_spec(text), {}).id
        ids = s.scalars(select(Run.id).where(Run.study_id == study_id)).all()
        for n, run_id in enumerate(ids):
            w = [0.2 + 0.01 * (n % 7), 0.2, 0.2, 0.2, 0.2 - 0.01 * (n % 7)]
            s.execute(insert(TestPoint), [dict(run_id=run_id, idx=i, step=i * 1000, episode=i, ret=-1234.5 + i,
                                               weights=w, choices=[20, 20, 20, 20, 20],
                                               mean_abs_td=[0.5, 0.25, 0.125, 1.5, 3.0]) for i in range(points)])
        s.execute(Run.__table__.update().where(Run.study_id == study_id).values(status="done", progress_step=1000))
        s.commit()


def measure(url: str, way: str) -> dict:
    """One way's peak memory, in a fresh process."""
    out = subprocess.run([sys.executable, "-c", MEASURE, url, way], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main() -> None:
    """Build or reuse the study, measure both ways, print them and their ratio."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--db", default=None, help="reuse (or build once) this SQLite database")
    args = ap.parse_args()
    from wqe.rl.hardware import machine_description

    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    tmp = tempfile.TemporaryDirectory()
    url = args.db or f"sqlite:///{Path(tmp.name) / 'bench.db'}"
    if not args.db or not Path(url.removeprefix("sqlite:///")).exists():
        build(url, args.runs, args.points)
    old, new = measure(url, "whole"), measure(url, "stream")
    assert old["sha"] == new["sha"], "the streamed CSV differs from the whole build"
    rows = args.runs * args.points * 5
    print(f"weights.csv: {rows} rows, {old['bytes'] / 2**20:.1f} MiB; the same bytes both ways")
    print(f"{'':24}{'whole build (before)':>22}{'streamed (now)':>18}{'old/new':>10}")
    print(f"{'tracemalloc peak (MiB)':24}{old['peak'] / 2**20:22.1f}{new['peak'] / 2**20:18.1f}"
          f"{old['peak'] / new['peak']:10.1f}")
    print(f"{'peak RSS growth (MiB)':24}{old['rss_kib'] / 1024:22.1f}{new['rss_kib'] / 1024:18.1f}"
          f"{old['rss_kib'] / max(new['rss_kib'], 1):10.1f}")


if __name__ == "__main__":
    main()
