"""``/api/studies``: the studies, their progress, and their analysis (tables, curves, W traces, pairs).

Every number comes from :mod:`wqe.analysis` or :func:`wqe.study.status.study_status`; these routes only look
things up and serve them.
"""

from __future__ import annotations

from typing import Annotated, Optional

from fastapi import APIRouter, Path, Query
from sqlalchemy import func, select
from sqlalchemy.orm import selectinload

from wqe.analysis import series
from wqe.analysis import tables as T  # noqa: N812
from wqe.store.models import Ensemble, Run, Study, TestPoint
from wqe.study.status import counts, coverage, study_status
from wqe.vocab import Aggregation, Mode
from wqe.web import schemas as S  # noqa: N812
from wqe.web.deps import (DB_INT, MAX_POINTS, NOT_FOUND, MaxPoints, SessionDep, StudyDep, ensemble_of,
                          not_found)
from wqe.web.serialize import (CSV_CONTENT, CSVResponse, csv_response, finite, finite_rows, interval, member_infos,
                               summary)

router = APIRouter(prefix="/api/studies")


@router.get("", response_model=list[S.StudySummary], tags=["studies"])
def list_studies(session: SessionDep) -> list[S.StudySummary]:
    """Every study with its progress."""
    return [summary(study_status(session, st)) for st in session.scalars(select(Study).order_by(Study.id))]


@router.get("/{name}", response_model=S.StudyDetail, responses=NOT_FOUND, tags=["studies"])
def get_study(study: StudyDep, session: SessionDep) -> S.StudyDetail:
    """A study: spec, axes, ensembles, runs per state in every cell, failed runs."""
    status = study_status(session, study)
    ens = session.scalars(select(Ensemble).where(Ensemble.study_id == study.id).order_by(Ensemble.id)
                          .options(selectinload(Ensemble.members))).all()  # not one query per ensemble
    return S.StudyDetail(summary=summary(status), spec=study.spec, overrides=study.overrides or {},
                         envs=list(study.spec["envs"]), groups=list(dict.fromkeys(e.group_name for e in ens)),
                         aggregations=T.study_aggregations(study), modes=list(study.spec["modes"]),
                         ensembles=[S.EnsembleInfo(id=e.id, env=e.env, group=e.group_name, members=member_infos(e))
                                    for e in ens],
                         cells=[S.CellCoverage(**c) for c in coverage(session, study)],
                         failed=[S.FailedRun(**vars(f)) for f in status.failed])


@router.get("/{name}/version", response_model=S.StudyVersion, responses=NOT_FOUND, tags=["studies"])
def study_version(study: StudyDep, session: SessionDep) -> S.StudyVersion:
    """Poll this cursor; refetch the study's aggregates only when it changes."""
    progress = session.scalar(select(func.coalesce(func.sum(Run.progress_step), 0)).where(Run.study_id == study.id))
    states = ",".join(f"{k}{v}" for k, v in sorted(counts(session, study.id).items()))
    points = session.scalar(select(func.count()).select_from(TestPoint).join(Run, Run.id == TestPoint.run_id)
                            .where(Run.study_id == study.id))
    return S.StudyVersion(version=f"{states};{progress};{points}")


@router.get("/{name}/tables", response_model=S.Tables, responses=NOT_FOUND, tags=["analysis"])
def get_tables(study: StudyDep, session: SessionDep) -> S.Tables:
    """The final, regret, regret_groups, paired and robust tables, with their columns (non-finite numbers null)."""
    tabs = T.study_tables(session, study)
    return S.Tables(columns={k: T.table_columns(study, k) for k in tabs},
                    **{k: finite_rows(rows) for k, rows in tabs.items()})


@router.get("/{name}/tuning", response_model=S.TuningTables, responses=NOT_FOUND, tags=["analysis"])
def get_tuning(study: StudyDep, session: SessionDep) -> S.TuningTables:
    """A tuning study's tuning curves (best so far against environment steps and compute, per tuner, with the
    retrained picks and the ensembles at their cost) and its trials with their hyperparameters; empty for
    other studies."""
    from wqe.analysis import tuning

    trial_columns, trials = tuning.trials_table(session, study)
    return S.TuningTables(columns=list(tuning.TUNING_COLUMNS), rows=finite_rows(tuning.tuning_table(session, study)),
                          trial_columns=trial_columns, trials=finite_rows(trials))


@router.get("/{name}/tables/{table}.csv", response_class=CSVResponse, responses={**CSV_CONTENT, **NOT_FOUND},
            tags=["analysis"])
def table_csv(study: StudyDep, session: SessionDep,
              # Declared as an enum, checked here: an unknown table is a missing resource (404), like a study.
              table: Annotated[str, Path(description=f"one of {', '.join(T.EXPORTS)}",
                                         json_schema_extra={"enum": list(T.EXPORTS)})]) -> CSVResponse:
    """One analysis table as a CSV download (columns: docs/studies.md)."""
    if table not in T.EXPORTS:
        raise not_found(f"no table {table!r}: choose one of {', '.join(T.EXPORTS)}")
    cols, rows = T.export_table(session, study, table)
    return csv_response(rows, cols, f"{study.name}-{table}.csv")


@router.get("/{name}/curves", response_model=list[S.CellCurve], responses=NOT_FOUND, tags=["analysis"])
def curves(study: StudyDep, session: SessionDep, env: Optional[str] = None, group: Optional[str] = None,
           aggregation: Optional[Aggregation] = None, mode: Optional[Mode] = None,
           max_points: MaxPoints = MAX_POINTS) -> list[S.CellCurve]:
    """Mean test return and 95% CI per test point over each matching cell's runs (Fig. 4); runs=0: no points yet."""
    return [S.CellCurve(env=c.env, group=c.group, aggregation=c.aggregation, mode=c.mode, runs=c.curve.runs,
                        step=c.curve.step, mean=[finite(e.mean) for e in c.curve.estimates],
                        ci_low=[finite(e.ci_low) for e in c.curve.estimates],
                        ci_high=[finite(e.ci_high) for e in c.curve.estimates])
            for c in series.cell_curves(session, study, env, group, aggregation, mode, max_points)]


@router.get("/{name}/weights", response_model=S.WeightTrace, responses=NOT_FOUND, tags=["analysis"])
def weights(study: StudyDep, session: SessionDep,
            ensemble_id: Annotated[int, Query(ge=0, le=DB_INT, description="an ensemble of the study")],
            aggregation: Aggregation, mode: Mode, max_points: MaxPoints = MAX_POINTS) -> S.WeightTrace:
    """Mean W and action-choice fractions per member over training for one ensemble (Fig. 5); runs=0: none yet."""
    ensemble = ensemble_of(session, study, ensemble_id)
    w = series.ensemble_weights(session, ensemble, aggregation, mode, max_points)
    return S.WeightTrace(ensemble_id=ensemble.id, env=ensemble.env, group=ensemble.group_name,
                         aggregation=aggregation, mode=mode, runs=w.runs, step=w.step,
                         members=member_infos(ensemble), weights=[[finite(x) for x in m] for m in w.weights],
                         choice_fraction=[[finite(x) for x in m] for m in w.choice_fraction])


@router.get("/{name}/pairs", response_model=S.Pairs, responses=NOT_FOUND, tags=["analysis"])
def pairs(study: StudyDep, session: SessionDep, a: Aggregation, b: Aggregation,
          env: Annotated[str, Query(description="an env of the study")], mode: Mode) -> S.Pairs:
    """Aggregations a and b on the same units (the paired table's definition and row, with its points)."""
    c = T.paired_comparison(T.run_performances(session, study), env, mode, a, b, T.pair_unit(study))
    return S.Pairs(env=env, mode=mode, a=a, b=b, unit=c.unit, n=c.diff.n,
                   points=[S.PairPoint(group=p.group, replicate=p.replicate, runs=p.runs, a=p.a, b=p.b)
                           for p in c.points],
                   mean_a=finite(c.est_a.mean), ci_a=interval(c.est_a), mean_b=finite(c.est_b.mean),
                   ci_b=interval(c.est_b), mean_diff=finite(c.diff.mean), ci_diff=interval(c.diff))
