"""Moving a study between databases (SQLite <-> PostgreSQL or any two URLs): everything it stored, checked.

A copy takes the study row (spec as written, resolved spec, overrides), its ensembles, members, runs (with
their status, attempts, performance and errors), and every run's episode returns and test points (curves, W
traces, action counts, |TD|); of a tuning study also its tuner streams, its trial and retrain records, and
its Optuna studies (copied first, by Optuna's ``copy_study`` on its own connections, trial ids remapped by
trial number; deleted again if the rest of the copy fails, and a copy of a live study whose trials ended
between the two reads is refused). It is one transaction on the destination: it commits only after the number of
rows of each kind there equals the source's, so a failed or refused copy leaves the destination as it was.

Ids are kept when none of them is taken in the destination (a fresh database), so every export, run ids
included, is identical there; otherwise rows get new ids and only the ``run_id`` columns of the exports differ.
A run that was running in the source is copied as pending (no worker holds it in the destination); its
checkpoint stays with the source's checkpoint folder, so it restarts from step 0 there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import func, insert, select, text
from sqlalchemy.orm import Session

from wqe.store.models import Ensemble, EpisodeReturn, Member, Run, Study, TestPoint, Tuner, TuningRun
from wqe.study.errors import QueueError
from wqe.vocab import TRIAL, RunStatus

CHUNK = 5000


@dataclass
class CopyReport:
    """What a copy moved: rows per table, whether ids were kept, runs that were running."""

    counts: dict[str, int] = field(default_factory=dict)
    kept_ids: bool = True
    requeued: int = 0


def _columns(model: Any) -> list[str]:
    return [c.key for c in model.__table__.columns]


def _rows(session: Session, model: Any, where: Any) -> list[dict[str, Any]]:
    cols = _columns(model)
    return [dict(zip(cols, row)) for row in session.execute(select(*(getattr(model, c) for c in cols)).where(where))]


def _count(session: Session, model: Any, where: Any) -> int:
    return int(session.scalar(select(func.count()).select_from(model).where(where)))


def _study_filters(study_id: int, run_ids: Any) -> dict[str, Any]:
    return {"ensembles": Ensemble.study_id == study_id,
            "members": Member.ensemble_id.in_(select(Ensemble.id).where(Ensemble.study_id == study_id)),
            "runs": Run.study_id == study_id,
            "episode_returns": EpisodeReturn.run_id.in_(run_ids),
            "test_points": TestPoint.run_id.in_(run_ids),
            "tuners": Tuner.study_id == study_id,
            "tuning_runs": TuningRun.run_id.in_(run_ids)}


@dataclass
class _Rows:
    """A study's rows in the source, read in one snapshot (its series are streamed later)."""

    study: Study
    run_ids: Any  # a SELECT of its run ids
    studies: list[dict[str, Any]]
    ensembles: list[dict[str, Any]]
    members: list[dict[str, Any]]
    runs: list[dict[str, Any]]
    tuners: list[dict[str, Any]]
    tuning_runs: list[dict[str, Any]]


def copy_study(source: Session, dest: Session, name: str) -> CopyReport:
    """Copy study ``name`` from ``source`` to ``dest`` (both at this code's schema); QueueError if it is not
    in the source, already in the destination, or the counts after the copy do not match."""
    rows = _read(source, dest, name)
    report = CopyReport()
    report.kept_ids = _ids_free(dest, rows)
    # A tuning study's Optuna studies go first (Optuna writes on its own connections); if the copy fails
    # after them, they are deleted again.
    dest.rollback()  # only reads so far; an SQLite snapshot older than Optuna's writes could not write after them
    trial_ids = _copy_optuna(source, dest, [t["optuna_study"] for t in rows.tuners])
    _check_no_trial_ended(dest, name, rows, trial_ids)
    try:
        study_id = _write(source, dest, rows, report, trial_ids)
        _verify(source, dest, name, rows.study.id, study_id, report)
        if report.kept_ids and dest.get_bind().dialect.name == "postgresql":
            # Explicit ids leave the serial sequences behind: move them past the largest id.
            for table in (m.__tablename__ for m in (Study, Ensemble, Member, Run, Tuner)):
                dest.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                                  f"(SELECT COALESCE(MAX(id), 1) FROM {table}))"))
        dest.commit()
    except BaseException:
        dest.rollback()
        _delete_optuna(dest, list(trial_ids))
        raise
    return report


def _read(source: Session, dest: Session, name: str) -> _Rows:
    """The study's rows in one snapshot of the source; QueueError if it is missing there or present in dest."""
    if source.get_bind().dialect.name == "postgresql":
        # Every read of the copy sees one snapshot, even while workers write (SQLite's read transaction
        # in WAL mode is one already).
        source.connection(execution_options={"isolation_level": "REPEATABLE READ"})
    study = source.scalar(select(Study).where(Study.name == name))
    if study is None:
        known = source.scalars(select(Study.name).order_by(Study.id)).all()
        raise QueueError(f"no study {name!r} in the source database (studies: {', '.join(known) or 'none'})")
    if dest.scalar(select(Study.id).where(Study.name == name)) is not None:
        raise QueueError(f"study {name!r} already exists in the destination database; it is never overwritten "
                         "(delete it there, or copy into another database)")
    src_runs = select(Run.id).where(Run.study_id == study.id)
    return _Rows(study, src_runs, _rows(source, Study, Study.id == study.id),
                 _rows(source, Ensemble, Ensemble.study_id == study.id),
                 _rows(source, Member, _study_filters(study.id, src_runs)["members"]),
                 _rows(source, Run, Run.study_id == study.id), _rows(source, Tuner, Tuner.study_id == study.id),
                 _rows(source, TuningRun, TuningRun.run_id.in_(src_runs)))


def _ids_free(dest: Session, rows: _Rows) -> bool:
    """Whether the destination has none of the rows' ids (then they are kept, and exports match column for
    column)."""
    return all(
        _count(dest, model, model.id.in_([r["id"] for r in table[i:i + 500]])) == 0  # SQLite caps bound values
        for model, table in ((Study, rows.studies), (Ensemble, rows.ensembles), (Member, rows.members),
                             (Run, rows.runs), (Tuner, rows.tuners))
        for i in range(0, len(table), 500))


def _check_no_trial_ended(dest: Session, name: str, rows: _Rows, trial_ids: dict[str, dict[int, int]]) -> None:
    """Optuna's studies are read after wqe's rows: a trial that ended (or was queued) in between would leave the
    two out of step. A trial Optuna holds that wqe's rows lack may only be one still running (it is queued in
    the destination by its next advance). QueueError (and the copied Optuna studies deleted) otherwise."""
    if not rows.tuners:
        return
    from wqe.study.tuning import adapter

    known = {(tr["tuner_id"], tr["number"]) for tr in rows.tuning_runs if tr["role"] == TRIAL}
    url = adapter.storage_url(dest)
    for t in rows.tuners:
        for number in adapter.ended_trials(url, t["optuna_study"]):
            if (t["id"], number) not in known:
                _delete_optuna(dest, list(trial_ids))
                raise QueueError(f"study {name!r} changed while it was copied (trial {number} of "
                                 f"{t['optuna_study']!r} ended meanwhile): stop its workers, or copy it again; "
                                 "nothing was written")


def _write(source: Session, dest: Session, rows: _Rows, report: CopyReport,
           trial_ids: dict[str, dict[int, int]]) -> int:
    """Insert the study's rows and stream its series into ``dest`` (not committed); returns the new study id."""
    def put(model: Any, table: list[dict[str, Any]]) -> dict[int, int]:
        # Insert rows; returns old id -> new id.
        mapping = {}
        for row in table:
            values = dict(row) if report.kept_ids else {k: v for k, v in row.items() if k != "id"}
            mapping[row["id"]] = dest.execute(insert(model).values(**values).returning(model.id)).scalar_one()
        return mapping

    study_id = put(Study, rows.studies)[rows.study.id]
    ens_ids = put(Ensemble, [{**e, "study_id": study_id} for e in rows.ensembles])
    put(Member, [{**m, "ensemble_id": ens_ids[m["ensemble_id"]]} for m in rows.members])
    for r in rows.runs:
        if r["status"] == RunStatus.running:
            report.requeued += 1
            r.update(status=RunStatus.pending, worker=None, lease_expires=None, progress_step=0)
    run_ids = put(Run, [{**r, "study_id": study_id, "ensemble_id": ens_ids[r["ensemble_id"]]} for r in rows.runs])
    for model in (EpisodeReturn, TestPoint):
        _copy_series(source, dest, model, rows.run_ids, run_ids)
    tuner_ids = put(Tuner, [{**t, "study_id": study_id, "lock_owner": None, "lock_until": None} for t in rows.tuners])
    names = {t["id"]: t["optuna_study"] for t in rows.tuners}
    for tr in rows.tuning_runs:
        trial = trial_ids[names[tr["tuner_id"]]].get(tr["number"]) if tr["role"] == TRIAL else None
        dest.execute(insert(TuningRun).values(**{**tr, "run_id": run_ids[tr["run_id"]],
                                                 "tuner_id": tuner_ids[tr["tuner_id"]], "optuna_trial_id": trial}))
    dest.flush()
    return study_id


def _copy_series(source: Session, dest: Session, model: Any, src_runs: Any, run_ids: dict[int, int]) -> None:
    """Stream a series table's rows of the study's runs into ``dest`` in chunks (a paper-size study holds
    millions of points)."""
    cols = _columns(model)
    q = select(*(getattr(model, c) for c in cols)).where(model.run_id.in_(src_runs))
    chunk: list[dict[str, Any]] = []
    for row in source.execute(q.execution_options(yield_per=CHUNK)):
        d = dict(zip(cols, row))
        d["run_id"] = run_ids[d["run_id"]]
        chunk.append(d)
        if len(chunk) >= CHUNK:
            dest.execute(insert(model), chunk)
            chunk = []
    if chunk:
        dest.execute(insert(model), chunk)


def _verify(source: Session, dest: Session, name: str, src_id: int, dst_id: int, report: CopyReport) -> None:
    """Count every table's rows of the study on both sides; QueueError (nothing written) if one differs."""
    src_filters = _study_filters(src_id, select(Run.id).where(Run.study_id == src_id))
    dst_filters = _study_filters(dst_id, select(Run.id).where(Run.study_id == dst_id))
    report.counts["studies"] = 1
    for table, model in (("ensembles", Ensemble), ("members", Member), ("runs", Run),
                         ("episode_returns", EpisodeReturn), ("test_points", TestPoint), ("tuners", Tuner),
                         ("tuning_runs", TuningRun)):
        n_src, n_dst = _count(source, model, src_filters[table]), _count(dest, model, dst_filters[table])
        if n_src != n_dst:
            raise QueueError(f"copy of study {name!r} checked {n_dst} {table} in the destination against "
                             f"{n_src} in the source; nothing was written")
        report.counts[table] = n_dst


def _copy_optuna(source: Session, dest: Session, names: list[str]) -> dict[str, dict[int, int]]:
    """Copy the named Optuna studies with Optuna's own ``copy_study``; returns each one's trial number ->
    trial id in the destination (ids are the destination's own)."""
    if not names:
        return {}
    from wqe.study.tuning import adapter

    src, dst = (adapter.storage_url(x) for x in (source, dest))
    taken = adapter.study_names(dst) & set(names)
    if taken:
        raise QueueError(f"the destination already holds the Optuna study {sorted(taken)[0]!r}; nothing was written")
    out: dict[str, dict[int, int]] = {}
    try:
        for name in names:
            out[name] = adapter.copy_stream(name, src, dst)
    except BaseException:
        _delete_optuna(dest, list(out) + [n for n in names if n not in out][:1])
        raise
    return out


def _delete_optuna(dest: Session, names: list[str]) -> None:
    if not names:
        return
    from wqe.study.tuning import adapter

    url = adapter.storage_url(dest)
    for name in names:
        adapter.delete_stream(url, name)  # nothing if never created
