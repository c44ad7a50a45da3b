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
from wqe.study.queue import QueueError
from wqe.vocab import RunStatus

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


def copy_study(source: Session, dest: Session, name: str) -> CopyReport:
    """Copy study ``name`` from ``source`` to ``dest`` (both at this code's schema); QueueError if it is not
    in the source, already in the destination, or the counts after the copy do not match."""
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
    studies = _rows(source, Study, Study.id == study.id)
    ensembles = _rows(source, Ensemble, Ensemble.study_id == study.id)
    members = _rows(source, Member, _study_filters(study.id, src_runs)["members"])
    runs = _rows(source, Run, Run.study_id == study.id)
    tuners = _rows(source, Tuner, Tuner.study_id == study.id)
    tuning_runs = _rows(source, TuningRun, TuningRun.run_id.in_(src_runs))
    report = CopyReport()
    # Ids stay as they are if the destination has none of them (then exports match column for column).
    report.kept_ids = all(
        _count(dest, model, model.id.in_([r["id"] for r in rows[i:i + 500]])) == 0  # SQLite caps bound values
        for model, rows in ((Study, studies), (Ensemble, ensembles), (Member, members), (Run, runs), (Tuner, tuners))
        for i in range(0, len(rows), 500))

    def put(model: Any, rows: list[dict[str, Any]]) -> dict[int, int]:
        """Insert rows; returns old id -> new id."""
        mapping = {}
        for row in rows:
            values = dict(row) if report.kept_ids else {k: v for k, v in row.items() if k != "id"}
            new_id = dest.execute(insert(model).values(**values).returning(model.id)).scalar_one()
            mapping[row["id"]] = new_id
        return mapping

    # A tuning study's Optuna studies go first (Optuna writes on its own connections); if the copy fails
    # after them, they are deleted again.
    dest.rollback()  # only reads so far; an SQLite snapshot older than Optuna's writes could not write after them
    trial_ids = _copy_optuna(source, dest, [t["optuna_study"] for t in tuners])
    # Optuna's studies are read after wqe's rows: a trial that ended (or was queued) in between would leave
    # the two out of step. A trial Optuna holds that wqe's rows lack may only be one still running (it is
    # queued in the destination by its next advance).
    known = {(tr["tuner_id"], tr["number"]) for tr in tuning_runs if tr["role"] == "trial"}
    if tuners:
        from wqe.study.tuning import adapter

        url = adapter.storage_url(dest)
        for t in tuners:
            for number in adapter.ended_trials(url, t["optuna_study"]):
                if (t["id"], number) not in known:
                    _delete_optuna(dest, list(trial_ids))
                    raise QueueError(f"study {name!r} changed while it was copied (trial {number} of "
                                     f"{t['optuna_study']!r} ended meanwhile): stop its workers, or copy it again; "
                                     "nothing was written")
    try:
        study_id = put(Study, studies)[study.id]
        ens_ids = put(Ensemble, [{**e, "study_id": study_id} for e in ensembles])
        put(Member, [{**m, "ensemble_id": ens_ids[m["ensemble_id"]]} for m in members])
        for r in runs:
            if r["status"] == RunStatus.running:
                report.requeued += 1
                r.update(status=RunStatus.pending, worker=None, lease_expires=None, progress_step=0)
        run_ids = put(Run, [{**r, "study_id": study_id, "ensemble_id": ens_ids[r["ensemble_id"]]} for r in runs])
        for model in (EpisodeReturn, TestPoint):
            # Series in chunks: a paper-size study holds millions of points.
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
        tuner_ids = put(Tuner, [{**t, "study_id": study_id, "lock_owner": None, "lock_until": None} for t in tuners])
        names = {t["id"]: t["optuna_study"] for t in tuners}
        for tr in tuning_runs:
            trial = trial_ids[names[tr["tuner_id"]]].get(tr["number"]) if tr["role"] == "trial" else None
            dest.execute(insert(TuningRun).values(**{**tr, "run_id": run_ids[tr["run_id"]],
                                                     "tuner_id": tuner_ids[tr["tuner_id"]], "optuna_trial_id": trial}))
        dest.flush()
        src_filters = _study_filters(study.id, src_runs)
        dst_filters = _study_filters(study_id, select(Run.id).where(Run.study_id == study_id))
        report.counts["studies"] = 1
        for table, model in (("ensembles", Ensemble), ("members", Member), ("runs", Run),
                             ("episode_returns", EpisodeReturn), ("test_points", TestPoint), ("tuners", Tuner),
                             ("tuning_runs", TuningRun)):
            n_src, n_dst = _count(source, model, src_filters[table]), _count(dest, model, dst_filters[table])
            if n_src != n_dst:
                raise QueueError(f"copy of study {name!r} checked {n_dst} {table} in the destination against "
                                 f"{n_src} in the source; nothing was written")
            report.counts[table] = n_dst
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
