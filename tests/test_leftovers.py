"""``platform db gc``: checkpoint files no live run owns are removed, everything else is left alone."""

import os
import subprocess
import sys
from datetime import timedelta

from sqlalchemy import delete, select

from wqe.store.engine import make_engine, sessions
from wqe.store.models import Run, Study
from wqe.study import queue
from wqe.study.worker.settings import checkpoint_scope

import helpers
from helpers import SUBPROCESS_ENV, tiny_spec


def gc(url, *extra):
    return subprocess.run([sys.executable, "-m", "wqe.cli", "db", "gc", "--db", url, *extra], env=SUBPROCESS_ENV,
                          capture_output=True, text=True, timeout=300)


def scope_of(S, name):
    with S() as s:
        st = s.scalar(select(Study).where(Study.name == name))
        return checkpoint_scope(st.name, st.created_at)


def test_gc_removes_what_no_live_run_owns_and_nothing_else(tmp_path):
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    helpers.new_study(url, tiny_spec(runs=1, steps=100), name="kept")  # 4 runs
    helpers.new_study(url, tiny_spec(runs=1, steps=100), name="gone")
    S = sessions(make_engine(url))
    root = tmp_path / "wqe.db.checkpoints"  # the default folder beside the SQLite file
    kept, gone = root / scope_of(S, "kept"), root / scope_of(S, "gone")
    with S() as s:
        ids = s.scalars(select(Run.id).join(Study).where(Study.name == "kept").order_by(Run.id)).all()
        gone_ids = s.scalars(select(Run.id).join(Study).where(Study.name == "gone")).all()
    failed, pending, running, done = ids
    with S() as s:  # the reaper fails a run after its last attempt (its worker never came back)
        s.execute(Run.__table__.update().where(Run.id.in_([pending, done, *gone_ids])).values(status="done"))
        s.commit()
        for _ in range(queue.MAX_ATTEMPTS):
            queue.claim(s, "farhost:1")
            s.commit()
            queue.reap(s, now=queue.utcnow() + timedelta(seconds=queue.LEASE_SECONDS + 1))
            s.commit()
        assert s.get(Run, failed).status == "failed"
        s.execute(Run.__table__.update().where(Run.id == pending).values(status="pending"))
        s.execute(Run.__table__.update().where(Run.id == running).values(status="running", worker="farhost:2"))
        s.commit()
    for folder, run_ids in ((kept, ids), (gone, gone_ids)):
        folder.mkdir(parents=True)
        for i in run_ids:
            (folder / f"run-{i}.ckpt").write_bytes(b"x" * 10)
    (kept / f".run-{running}.ckpt.ab12cd_3.tmp").write_bytes(b"x")  # a live run's write in progress
    (kept / f".run-{failed}.ckpt.zz9_q0.tmp").write_bytes(b"xy")  # a dead one's
    (kept / "notes.txt").write_text("mine")  # not a checkpoint: never touched
    outside = tmp_path / "precious.ckpt"
    outside.write_bytes(b"p")
    (kept / "run-999.ckpt").symlink_to(outside)  # a symlink is never followed nor removed
    (root / "other").mkdir()
    (root / "other" / f"run-{failed}.ckpt").write_bytes(b"o")  # not a study folder by its name
    with S() as s:  # the study is deleted from the database (its runs go with it)
        s.execute(delete(Study).where(Study.name == "gone"))
        s.commit()
    before = sorted(p for p in root.rglob("*"))

    dry = gc(url, "--dry-run")
    assert dry.returncode == 0, dry.stderr
    assert sorted(p for p in root.rglob("*")) == before  # --dry-run removes nothing ...
    lines = dry.stdout.strip().splitlines()
    expected = {kept / f"run-{failed}.ckpt", kept / f"run-{done}.ckpt", kept / f".run-{failed}.ckpt.zz9_q0.tmp",
                *(gone / f"run-{i}.ckpt" for i in gone_ids)}
    listed = {line.split(" ", 2)[2].rsplit(" (", 1)[0] for line in lines[:-1]}
    assert listed == {str(p) for p in expected} | {f"{gone}/"}, dry.stdout  # ... but lists it
    assert lines[-1] == f"{root}: would remove {len(expected)} checkpoint files ({10 * 6 + 2} bytes) and 1 study folders"

    out = gc(url)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == (f"{root}: removed {len(expected)} checkpoint files "
                                                   f"({10 * 6 + 2} bytes) and 1 study folders")
    left = sorted(p for p in root.rglob("*"))
    assert left == sorted(set(before) - expected - {gone} - set(gone.iterdir() if gone.exists() else ()))
    assert not gone.exists() and outside.read_bytes() == b"p" and os.path.islink(kept / "run-999.ckpt")
    assert (kept / f"run-{pending}.ckpt").exists() and (kept / f"run-{running}.ckpt").exists()
    assert (kept / f".run-{running}.ckpt.ab12cd_3.tmp").exists() and (kept / "notes.txt").read_text() == "mine"
    assert (root / "other" / f"run-{failed}.ckpt").exists()
    again = gc(url)
    assert again.stdout.strip() == f"{root}: removed 0 checkpoint files (0 bytes) and 0 study folders"


def test_gc_keeps_unknown_studies_in_a_folder_given_by_hand(tmp_path):
    # A folder named by --checkpoint-dir (or WQE_CHECKPOINT_DIR) may be shared by several databases: a study
    # folder this database does not hold may be another database's live study, kept unless --remove-unknown.
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    helpers.new_study(url, tiny_spec(runs=1, steps=100), name="mine")
    S = sessions(make_engine(url))
    shared = tmp_path / "shared"
    mine, theirs = shared / scope_of(S, "mine"), shared / "study-0123456789abcdef"
    with S() as s:
        run_id = s.scalars(select(Run.id)).first()
        s.execute(Run.__table__.update().where(Run.id == run_id).values(status="done"))
        s.commit()
    for folder in (mine, theirs):
        folder.mkdir(parents=True)
        (folder / f"run-{run_id}.ckpt").write_bytes(b"x" * 10)
    kept = gc(url, "--checkpoint-dir", str(shared))
    assert kept.returncode == 0, kept.stderr
    assert not (mine / f"run-{run_id}.ckpt").exists()  # this database's done run: removed
    assert (theirs / f"run-{run_id}.ckpt").exists()  # another database's, maybe live: kept
    removed = gc(url, "--checkpoint-dir", str(shared), "--remove-unknown")
    assert removed.returncode == 0, removed.stderr
    assert not theirs.exists() and mine.is_dir()  # "mine" still has pending runs: its folder stays
    assert removed.stdout.strip().splitlines()[-1] == f"{shared}: removed 1 checkpoint files (10 bytes) and 1 study folders"
