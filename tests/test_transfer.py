"""``platform study copy``: a study moves SQLite -> PostgreSQL -> SQLite with every row, and exports the same."""

import subprocess
import sys

from sqlalchemy import func, select

from wqe.analysis import exports as T  # noqa: N812
from wqe.store.engine import make_engine, sessions
from wqe.store.models import EpisodeReturn, Run, Study, TestPoint
from wqe.study import worker

import helpers
from helpers import SUBPROCESS_ENV, tiny_spec


def cli(*args):
    return subprocess.run([sys.executable, "-m", "wqe.cli", *args], env=SUBPROCESS_ENV, capture_output=True,
                          text=True, timeout=300)


def exports(url, name="s"):
    import io

    S = sessions(make_engine(url))
    out = {}
    with S() as s:
        study = s.scalar(select(Study).where(Study.name == name))
        for table in T.EXPORTS:
            columns, rows = T.export_table(s, study, table)
            buf = io.StringIO()
            T.write_csv(buf, columns, rows)
            out[table] = buf.getvalue()
        states = sorted(s.execute(select(Run.seed, Run.aggregation, Run.mode, Run.status, Run.attempts,
                                         Run.performance, Run.error).where(Run.study_id == study.id)).all())
    return out, states


def test_copy_sqlite_to_postgres_and_back_keeps_everything(tmp_path, pg_url):
    src = f"sqlite:///{tmp_path / 'a.db'}"
    back = f"sqlite:///{tmp_path / 'b.db'}"
    helpers.new_study(src, tiny_spec(2, 200))  # 8 runs
    worker.work(src, pack=4, checkpoints=worker.CheckpointSettings(None, 0.0))
    with sessions(make_engine(src))() as s:  # one run failed, one still pending: states travel too
        ids = s.scalars(select(Run.id).order_by(Run.id)).all()
        s.execute(Run.__table__.update().where(Run.id == ids[0]).values(status="failed", error="the task failed"))
        s.execute(Run.__table__.update().where(Run.id == ids[1]).values(status="pending", performance=None))
        s.commit()
        n_points = s.scalar(select(func.count()).select_from(TestPoint)) + \
            s.scalar(select(func.count()).select_from(EpisodeReturn))
    first = cli("study", "copy", "s", "--from", src, "--to", pg_url)
    assert first.returncode == 0, first.stderr
    assert "copied study 's': 8 runs" in first.stdout and "counts match" in first.stdout
    second = cli("study", "copy", "s", "--from", pg_url, "--to", back)
    assert second.returncode == 0, second.stderr
    original, pg, final = exports(src), exports(pg_url), exports(back)
    assert original == pg == final  # every export table, byte for byte, and every run's state
    # The study's checkpoint key travels with it (docs/studies.md, Trust model): a checkpoint the source's workers
    # wrote stays valid for the copy's (same study folder: name and creation time travel too).
    stored = []
    for url in (src, pg_url, back):
        with sessions(make_engine(url))() as s:
            stored.append(s.execute(select(Study.checkpoint_key, Study.created_at).where(Study.name == "s")).one())
    assert len(stored[0][0]) == 32 and stored[0] == stored[1] == stored[2]
    assert len(original[0]["curves"].splitlines()) > n_points // 2 and original[1][0][3] in ("failed", "pending", "done")
    with sessions(make_engine(back))() as s:
        assert s.scalar(select(func.count()).select_from(TestPoint)) + \
            s.scalar(select(func.count()).select_from(EpisodeReturn)) == n_points
    # Never over an existing study: one line, exit 2, nothing changed.
    again = cli("study", "copy", "s", "--from", src, "--to", back)
    assert again.returncode == 2 and "already exists in the destination" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1
    assert exports(back) == final
    missing = cli("study", "copy", "nope", "--from", src, "--to", back)
    assert missing.returncode == 2 and "no study 'nope' in the source" in missing.stderr
    # A second study copied into a database whose ids are taken gets new ids; everything else still matches.
    helpers.new_study(src, tiny_spec(1, 100), name="t")
    worker.work(src, pack=4, checkpoints=worker.CheckpointSettings(None, 0.0))
    helpers.new_study(back, tiny_spec(1, 100), name="u")  # takes the ids 't' has in the source
    third = cli("study", "copy", "t", "--from", src, "--to", back)
    assert third.returncode == 0 and "rows got new ids" in third.stdout, third.stdout + third.stderr
    a, b = exports(src, "t"), exports(back, "t")
    assert a[1] == b[1]
    for table in ("regret", "final", "paired"):
        assert a[0][table] == b[0][table]
    strip = lambda csv: [line.split(",", 1)[1] for line in csv.splitlines()[1:]]  # noqa: E731 - drop run_id
    assert strip(a[0]["curves"]) == strip(b[0]["curves"]) and strip(a[0]["weights"]) == strip(b[0]["weights"])
