"""Runs: a study's runs table, and one run's state and test/training series (polled with cursors)."""

from __future__ import annotations

from typing import Annotated, Optional

from fastapi import APIRouter, Query
from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.store.models import Ensemble, EpisodeReturn, Run, Study, TestPoint
from wqe.vocab import RunStatus
from wqe.web import schemas as S  # noqa: N812
from wqe.web.deps import BUSY, DB_INT, HEAVY, NOT_FOUND, RunDep, SessionDep, StudyDep
from wqe.web.serialize import CSV_CONTENT, CSVResponse, csv_response, finite, member_infos, run_row

router = APIRouter(tags=["runs"])

RUN_COLUMNS = ["id", "env", "group", "aggregation", "mode", "seed", "status", "progress_step", "steps_total",
               "performance", "error"]


def study_runs(session: Session, study: Study, status: Optional[RunStatus] = None) -> list[S.RunRow]:
    """The runs of ``study`` in id order, optionally only those in ``status``."""
    q = select(Run).where(Run.study_id == study.id).order_by(Run.id)
    if status is not None:
        q = q.where(Run.status == status.value)
    return [run_row(r) for r in session.scalars(q)]


def run_series(session: Session, run: Run, after_test: int = -1, after_episode: int = 0) -> S.RunPoints:
    """A run's test points with idx > ``after_test`` and episodes > ``after_episode``, with the next cursors."""
    tps = session.scalars(select(TestPoint).where(TestPoint.run_id == run.id, TestPoint.idx > after_test)
                          .order_by(TestPoint.idx)).all()
    eps = session.scalars(select(EpisodeReturn).where(EpisodeReturn.run_id == run.id,
                                                      EpisodeReturn.episode > after_episode)
                          .order_by(EpisodeReturn.episode)).all()
    # finite(): JSON has no NaN, and a diverged run may have stored one.
    return S.RunPoints(status=run.status, progress_step=run.progress_step,
                       tests=[S.TestPointOut(idx=t.idx, step=t.step, episode=t.episode, ret=finite(t.ret),
                                             weights=[finite(w) for w in t.weights], choices=t.choices,
                                             mean_abs_td=[finite(x) for x in t.mean_abs_td]) for t in tps],
                       episodes=[S.EpisodeOut(episode=e.episode, step=e.step, ret=finite(e.ret)) for e in eps],
                       next_test=tps[-1].idx if tps else after_test,
                       next_episode=eps[-1].episode if eps else after_episode)


@router.get("/api/studies/{name}/runs", response_model=list[S.RunRow], responses=NOT_FOUND)
def list_runs(study: StudyDep, session: SessionDep, status: Optional[RunStatus] = None) -> list[S.RunRow]:
    """The runs of a study (id, cell, seed, state, performance), optionally of one state."""
    return study_runs(session, study, status)


@router.get("/api/studies/{name}/runs.csv", response_class=CSVResponse,
            responses={**CSV_CONTENT, **NOT_FOUND, **BUSY}, dependencies=HEAVY)
def runs_csv(study: StudyDep, session: SessionDep) -> CSVResponse:
    """The runs table as CSV (failed runs carry their error)."""
    return csv_response([r.model_dump(mode="json") for r in study_runs(session, study)], RUN_COLUMNS,
                        f"{study.name}-runs.csv")


@router.get("/api/runs/{run_id}", response_model=S.RunInfo, responses=NOT_FOUND)
def get_run(run: RunDep, session: SessionDep) -> S.RunInfo:
    """One run: cell, state, members, error."""
    return S.RunInfo(**run_row(run).model_dump(), study=session.get(Study, run.study_id).name,
                     attempts=run.attempts, worker=run.worker, config=run.config,
                     members=member_infos(session.get(Ensemble, run.ensemble_id)))


@router.get("/api/runs/{run_id}/points", response_model=S.RunPoints, responses=NOT_FOUND)
def run_points(run: RunDep, session: SessionDep,
               after_test: Annotated[int, Query(ge=-1, le=DB_INT, description="test index cursor")] = -1,
               after_episode: Annotated[int, Query(ge=0, le=DB_INT, description="episode cursor")] = 0
               ) -> S.RunPoints:
    """Test points with idx > after_test and episodes > after_episode: poll with the returned cursors."""
    return run_series(session, run, after_test, after_episode)


@router.get("/api/runs/{run_id}/points.csv", response_class=CSVResponse,
            responses={**CSV_CONTENT, **NOT_FOUND, **BUSY}, dependencies=HEAVY)
def run_points_csv(run: RunDep, session: SessionDep) -> CSVResponse:
    """A run's test points as CSV (W, choices and |TD| per member as columns)."""
    p = run_series(session, run)
    n = len(p.tests[0].weights) if p.tests else 0
    cols = ["step", "episode", "return", *(f"{k}{i}" for k in ("w", "choices", "td") for i in range(n))]
    rows = [{"step": t.step, "episode": t.episode, "return": t.ret,
             **{f"w{i}": t.weights[i] for i in range(n)}, **{f"choices{i}": t.choices[i] for i in range(n)},
             **{f"td{i}": t.mean_abs_td[i] for i in range(n)}} for t in p.tests]
    return csv_response(rows, cols, f"run-{run.id}-points.csv")
