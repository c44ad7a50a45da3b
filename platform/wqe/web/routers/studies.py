"""``/api/studies``: the studies, their progress, and their analysis (tables, curves, W traces, pairs).

Every number comes from :mod:`wqe.analysis` or :func:`wqe.study.status.study_status`; these routes only look
things up and serve them.
"""

from __future__ import annotations

from typing import Annotated, Optional

from fastapi import APIRouter, Path, Query, Request
from sqlalchemy import func, select
from sqlalchemy.orm import Session, selectinload

from wqe.analysis import exports, series, tuning
from wqe.analysis.runs import RunQuery, load_performances, load_points, load_runs
from wqe.analysis.tables import pair_unit, paired_comparison
from wqe.store.models import Ensemble, Run, Study, TestPoint
from wqe.stored_spec import StoredSpec
from wqe.study.estimate.record import latest_estimate
from wqe.study.status import counts, coverage, study_status
from wqe.vocab import Mode, describe_factors
from wqe.web import schemas as S  # noqa: N812
from wqe.web.deps import (BUSY, DB_INT, HEAVY, MAX_POINTS, NOT_FOUND, AggregationLabel, MaxPoints, SessionDep,
                          StudyDep, ensemble_of, not_found)
from wqe.web.serialize import (CSV_CONTENT, CSVResponse, csv_response, estimate_info, finite, finite_rows, interval,
                               member_infos, summary)

router = APIRouter(prefix="/api/studies")


@router.get("", response_model=list[S.StudySummary], tags=["studies"])
def list_studies(session: SessionDep) -> list[S.StudySummary]:
    """Every study with its progress."""
    return [summary(study_status(session, st)) for st in session.scalars(select(Study).order_by(Study.id))]


@router.get("/{name}", response_model=S.StudyDetail, responses=NOT_FOUND, tags=["studies"])
def get_study(study: StudyDep, session: SessionDep) -> S.StudyDetail:
    """A study: spec, axes, ensembles, runs per state in every cell, failed runs, and its recorded estimate."""
    status, spec = study_status(session, study), StoredSpec.of(study)
    ens = session.scalars(select(Ensemble).where(Ensemble.study_id == study.id).order_by(Ensemble.id)
                          .options(selectinload(Ensemble.members))).all()  # not one query per ensemble
    return S.StudyDetail(summary=summary(status), spec=study.spec, overrides=study.overrides or {},
                         envs=list(spec.envs), groups=list(dict.fromkeys(e.group_name for e in ens)),
                         aggregations=spec.aggregation_labels(), modes=list(spec.modes),
                         factors=spec.factor_levels() if spec.has_factors else {},
                         factors_text=describe_factors(spec.factor_levels()) if spec.has_factors else "",
                         ensembles=[S.EnsembleInfo(id=e.id, env=e.env, group=e.group_name, members=member_infos(e))
                                    for e in ens],
                         cells=[S.CellCoverage(**c) for c in coverage(session, study)],
                         failed=[S.FailedRun(**vars(f)) for f in status.failed],
                         estimate=estimate_info(latest_estimate(session, study.id)))


def version_cursor(session: Session, study: Study) -> str:
    """The study's version cursor: its runs per state, their steps and their test points; it changes whenever
    a run moves, progresses, tests or finishes."""
    progress = session.scalar(select(func.coalesce(func.sum(Run.progress_step), 0)).where(Run.study_id == study.id))
    states = ",".join(f"{k}{v}" for k, v in sorted(counts(session, study.id).items()))
    points = session.scalar(select(func.count()).select_from(TestPoint).join(Run, Run.id == TestPoint.run_id)
                            .where(Run.study_id == study.id))
    return f"{states};{progress};{points}"


@router.get("/{name}/version", response_model=S.StudyVersion, responses=NOT_FOUND, tags=["studies"])
def study_version(study: StudyDep, session: SessionDep) -> S.StudyVersion:
    """Poll this cursor; refetch the study's aggregates only when it changes."""
    return S.StudyVersion(version=version_cursor(session, study))


@router.get("/{name}/tables", response_model=S.Tables, responses={**NOT_FOUND, **BUSY}, tags=["analysis"],
            dependencies=HEAVY)
def get_tables(request: Request, study: StudyDep, session: SessionDep) -> S.Tables:
    """The final, regret, regret_groups, paired and robust tables, with their columns (non-finite numbers null);
    computed once per version of the study (they change only when its runs do)."""
    def compute() -> S.Tables:
        tabs, spec = exports.study_tables(session, study), StoredSpec.of(study)
        return S.Tables(columns={k: exports.table_columns(spec, k) for k in tabs},
                        **{k: finite_rows(rows) for k, rows in tabs.items()})

    # The study's id, name and creation time with the cursor: a study deleted and made anew under the same name
    # (and perhaps the same id) is another key.
    key = (study.id, study.name, study.created_at, version_cursor(session, study))
    return request.app.state.tables_cache.get(key, compute)


@router.get("/{name}/tuning", response_model=S.TuningTables, responses=NOT_FOUND, tags=["analysis"])
def get_tuning(study: StudyDep, session: SessionDep) -> S.TuningTables:
    """A tuning study's tuning curves (best so far against environment steps and compute, per tuner, with the
    retrained picks and the ensembles at their cost) and its trials with their hyperparameters; empty for
    other studies."""
    data = exports.load_for(session, study, "tuning")  # the same records make both tables
    trial_columns, trials = tuning.trials_table(data)
    return S.TuningTables(columns=list(tuning.TUNING_COLUMNS), rows=finite_rows(tuning.tuning_table(data)),
                          trial_columns=trial_columns, trials=finite_rows(trials))


@router.get("/{name}/tables/{table}.csv", response_class=CSVResponse,
            responses={**CSV_CONTENT, **NOT_FOUND, **BUSY}, tags=["analysis"], dependencies=HEAVY)
def table_csv(study: StudyDep, session: SessionDep,
              # Declared as an enum, checked here: an unknown table is a missing resource (404), like a study.
              table: Annotated[str, Path(description=f"one of {', '.join(exports.EXPORTS)}",
                                         json_schema_extra={"enum": list(exports.EXPORTS)})]) -> CSVResponse:
    """One analysis table as a CSV download (columns: docs/studies.md)."""
    if table not in exports.EXPORTS:
        raise not_found(f"no table {table!r}: choose one of {', '.join(exports.EXPORTS)}")
    if table in exports.STREAMED:  # the long tables: read from the store in chunks as the response is sent
        cols, rows = exports.table_columns(StoredSpec.of(study), table), exports.streamed_rows(session, study, table)
    else:
        cols, rows = exports.export_table(session, study, table)
    return csv_response(rows, cols, f"{study.name}-{table}.csv")


@router.get("/{name}/curves", response_model=list[S.CellCurve], responses=NOT_FOUND, tags=["analysis"])
def curves(study: StudyDep, session: SessionDep, env: Optional[str] = None, group: Optional[str] = None,
           aggregation: Optional[AggregationLabel] = None, mode: Optional[Mode] = None,
           max_points: MaxPoints = MAX_POINTS) -> list[S.CellCurve]:
    """Mean test return and 95% CI per test point over each matching cell's runs (Fig. 4); runs=0: no points yet."""
    cells = RunQuery(study.id, env=env, group=group, aggregation=aggregation, mode=mode)
    live = RunQuery(study.id, series.LIVE, env=env, group=group, aggregation=aggregation, mode=mode)
    return [S.CellCurve(env=c.env, group=c.group, aggregation=c.aggregation, mode=c.mode, runs=c.curve.runs,
                        step=c.curve.step, mean=[finite(e.mean) for e in c.curve.estimates],
                        ci_low=[finite(e.ci_low) for e in c.curve.estimates],
                        ci_high=[finite(e.ci_high) for e in c.curve.estimates])
            for c in series.cell_curves(load_runs(session, cells), load_points(session, live), max_points=max_points)]


@router.get("/{name}/weights", response_model=S.WeightTrace, responses=NOT_FOUND, tags=["analysis"])
def weights(study: StudyDep, session: SessionDep,
            ensemble_id: Annotated[int, Query(ge=0, le=DB_INT, description="an ensemble of the study")],
            aggregation: AggregationLabel, mode: Mode, max_points: MaxPoints = MAX_POINTS) -> S.WeightTrace:
    """Mean W and action-choice fractions per member over training for one ensemble (Fig. 5); runs=0: none yet."""
    ensemble = ensemble_of(session, study, ensemble_id)
    runs = RunQuery(study.id, series.LIVE, ensemble_id=ensemble.id, aggregation=aggregation, mode=mode)
    w = series.ensemble_weights(load_runs(session, runs), load_points(session, runs), ensemble.id,
                                len(ensemble.members), aggregation, mode, max_points)
    return S.WeightTrace(ensemble_id=ensemble.id, env=ensemble.env, group=ensemble.group_name,
                         aggregation=aggregation, mode=mode, runs=w.runs, step=w.step,
                         members=member_infos(ensemble), weights=[[finite(x) for x in m] for m in w.weights],
                         choice_fraction=[[finite(x) for x in m] for m in w.choice_fraction])


@router.get("/{name}/pairs", response_model=S.Pairs, responses=NOT_FOUND, tags=["analysis"])
def pairs(study: StudyDep, session: SessionDep, a: AggregationLabel, b: AggregationLabel,
          env: Annotated[str, Query(description="an env of the study")], mode: Mode) -> S.Pairs:
    """Aggregations a and b on the same units (the paired table's definition and row, with its points)."""
    c = paired_comparison(load_performances(session, study), env, mode, a, b, pair_unit(StoredSpec.of(study)))
    return S.Pairs(env=env, mode=mode, a=a, b=b, unit=c.unit, n=c.diff.n,
                   points=[S.PairPoint(group=p.group, replicate=p.replicate, runs=p.runs, a=p.a, b=p.b)
                           for p in c.points],
                   mean_a=finite(c.est_a.mean), ci_a=interval(c.est_a), mean_b=finite(c.est_b.mean),
                   ci_b=interval(c.est_b), mean_diff=finite(c.diff.mean), ci_diff=interval(c.diff),
                   p_value=finite(c.p_value))
