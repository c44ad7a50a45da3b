"""A study's runs and their series, loaded from the store as plain records: the analysis layer's only queries.

Loading is kept apart from computing, as optuna-dashboard keeps its ``_storage`` apart from its
``_pareto_front`` and ``_importance``: the functions here read the store and return frozen records (no ORM
objects, no session); :mod:`wqe.analysis.tables`, :mod:`wqe.analysis.tuning` and :mod:`wqe.analysis.series`
compute from those records only, so a table can be tested on records built by hand.

- :class:`RunQuery`: which runs to read (a study's, optionally of some states, one ensemble or one cell).
- :func:`load_runs`, :func:`load_points`, :func:`load_episodes`: runs, their test points, their training
  episodes (:func:`iter_points`, :func:`iter_episodes`: the same read in chunks, for streamed CSVs); :func:`load_ensembles`: the ensembles with their members' configs; :func:`load_trials`: a tuning
  study's trials and retrains.
- :class:`StudyRecords` and :func:`load_study`: all of that for one study, loaded once (the report's input).
- :class:`RunPerf` and :func:`run_performances`: each done run with its performance recomputed from its points.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Collection, Iterator, Mapping, Optional, Sequence

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from wqe.measure import performance
from wqe.store.models import Ensemble, EpisodeReturn, Member, Run, Study, TestPoint, Tuner, TuningRun
from wqe.stored_spec import StoredSpec
from wqe.vocab import RunStatus

DONE = (RunStatus.done.value,)


@dataclass(frozen=True)
class RunRecord:
    """One run (a row of ``runs``): its cell, seed and state."""

    id: int
    env: str
    group: str
    aggregation: str
    mode: str
    seed: int
    replicate: int
    ensemble_id: int
    status: str
    steps_total: int
    progress_step: int
    compute_seconds: Optional[float]
    precision: Optional[str] = None  # what it computed in (fp32/bf16), once it ended (schema 0007)


@dataclass(frozen=True)
class PointRecord:
    """One greedy test of a run: its return, and W, action-choice counts and mean |TD| per member."""

    run_id: int
    idx: int
    step: int
    episode: int
    ret: float
    weights: Sequence[Optional[float]]
    choices: Sequence[int]
    mean_abs_td: Sequence[Optional[float]]


@dataclass(frozen=True)
class EpisodeRecord:
    """One training episode's return."""

    run_id: int
    episode: int
    step: int
    ret: float


@dataclass(frozen=True)
class EnsembleRecord:
    """One ensemble of a study, with its members' configs in member order."""

    id: int
    env: str
    group: str
    members: tuple[Mapping[str, Any], ...]


@dataclass(frozen=True)
class TrialRecord:
    """One tuning run (``wqe_tuning_runs``): a trial or a retrain of a tuner stream, and what was told."""

    run_id: int
    tuner: str
    seed: int
    role: str
    number: int
    told: str
    params: Mapping[str, Any]


@dataclass
class RunPerf:
    """One finished run and its recomputed final performance."""

    run_id: int
    env: str
    group: str
    aggregation: str
    mode: str
    seed: int
    replicate: int
    performance: float


@dataclass(frozen=True)
class RunQuery:
    """Which runs of a study to read: optionally only some states, one ensemble, or the runs of one cell."""

    study_id: int
    statuses: Optional[Collection[str]] = None
    ensemble_id: Optional[int] = None
    env: Optional[str] = None
    group: Optional[str] = None
    aggregation: Optional[str] = None
    mode: Optional[str] = None

    def where(self) -> list[Any]:
        """The query's conditions on ``runs``."""
        out: list[Any] = [Run.study_id == self.study_id]
        if self.statuses is not None:
            out.append(Run.status.in_(list(self.statuses)))
        for col, val in ((Run.ensemble_id, self.ensemble_id), (Run.env, self.env), (Run.group_name, self.group),
                         (Run.aggregation, self.aggregation), (Run.mode, self.mode)):
            if val is not None:
                out.append(col == val)
        return out


def load_runs(session: Session, query: RunQuery) -> list[RunRecord]:
    """The runs the query selects, in id order."""
    rows = session.execute(select(Run.id, Run.env, Run.group_name, Run.aggregation, Run.mode, Run.seed, Run.replicate,
                                  Run.ensemble_id, Run.status, Run.steps_total, Run.progress_step,
                                  Run.compute_seconds, Run.precision).where(*query.where()).order_by(Run.id))
    return [RunRecord(*row) for row in rows]


def points_select(query: RunQuery) -> Select[Any]:
    """The test points of the runs the query selects, ordered by run id and test index."""
    return (select(TestPoint.run_id, TestPoint.idx, TestPoint.step, TestPoint.episode, TestPoint.ret,
                   TestPoint.weights, TestPoint.choices, TestPoint.mean_abs_td)
            .join(Run, Run.id == TestPoint.run_id).where(*query.where()).order_by(TestPoint.run_id, TestPoint.idx))


def episodes_select(query: RunQuery) -> Select[Any]:
    """The training episodes of the runs the query selects, ordered by run id and episode."""
    return (select(EpisodeReturn.run_id, EpisodeReturn.episode, EpisodeReturn.step, EpisodeReturn.ret)
            .join(Run, Run.id == EpisodeReturn.run_id).where(*query.where())
            .order_by(EpisodeReturn.run_id, EpisodeReturn.episode))


def load_points(session: Session, query: RunQuery) -> dict[int, tuple[PointRecord, ...]]:
    """The test points of the runs the query selects, in test order, by run id (runs without points absent)."""
    out: dict[int, list[PointRecord]] = {}
    for row in session.execute(points_select(query)):
        out.setdefault(row[0], []).append(PointRecord(*row))
    return {run_id: tuple(pts) for run_id, pts in out.items()}


def load_episodes(session: Session, query: RunQuery) -> list[EpisodeRecord]:
    """The training episodes of the runs the query selects, by run id and episode."""
    return [EpisodeRecord(*row) for row in session.execute(episodes_select(query))]


def iter_points(session: Session, query: RunQuery, chunk: int = 1000) -> Iterator[PointRecord]:
    """:func:`load_points`' points one at a time, read from the store ``chunk`` rows at a time (a CSV stream
    holds one chunk in memory, not the study)."""
    for row in session.execute(points_select(query).execution_options(yield_per=chunk)):
        yield PointRecord(*row)


def iter_episodes(session: Session, query: RunQuery, chunk: int = 1000) -> Iterator[EpisodeRecord]:
    """:func:`load_episodes`' episodes one at a time, read ``chunk`` rows at a time."""
    for row in session.execute(episodes_select(query).execution_options(yield_per=chunk)):
        yield EpisodeRecord(*row)


def load_ensembles(session: Session, study_id: int) -> dict[int, EnsembleRecord]:
    """The study's ensembles in id order, each with its members' configs in member order."""
    members: dict[int, list[Mapping[str, Any]]] = {}
    for ensemble_id, config in session.execute(select(Member.ensemble_id, Member.config).join(
            Ensemble, Ensemble.id == Member.ensemble_id).where(Ensemble.study_id == study_id)
            .order_by(Member.ensemble_id, Member.position)):
        members.setdefault(ensemble_id, []).append(config)
    rows = session.execute(select(Ensemble.id, Ensemble.env, Ensemble.group_name).where(
        Ensemble.study_id == study_id).order_by(Ensemble.id))
    return {i: EnsembleRecord(i, env, group, tuple(members.get(i, ()))) for i, env, group in rows}


def load_trials(session: Session, study_id: int) -> list[TrialRecord]:
    """A tuning study's trials and retrains (none for other studies), by run id."""
    rows = session.execute(select(TuningRun.run_id, Tuner.tuner, Tuner.seed, TuningRun.role, TuningRun.number,
                                  TuningRun.state, TuningRun.params).join(Tuner, Tuner.id == TuningRun.tuner_id)
                           .where(Tuner.study_id == study_id).order_by(TuningRun.run_id))
    return [TrialRecord(run_id, tuner, seed, role, number, told, dict(params))
            for run_id, tuner, seed, role, number, told, params in rows]


@dataclass(frozen=True)
class StudyRecords:
    """What a study's tables and figures are computed from: its spec, runs, points, ensembles and trials.

    ``points`` holds the test points of the runs that were loaded with them (every run by default; the tables
    pick the runs they use by state, so loading more points than a table needs never changes it); ``episodes``
    is empty unless asked for (only the ``curves`` export needs them)."""

    spec: StoredSpec
    runs: tuple[RunRecord, ...]
    points: Mapping[int, tuple[PointRecord, ...]]
    ensembles: Mapping[int, EnsembleRecord] = field(default_factory=dict)
    trials: tuple[TrialRecord, ...] = ()
    episodes: tuple[EpisodeRecord, ...] = ()

    def points_of(self, run_id: int) -> tuple[PointRecord, ...]:
        """A run's test points in test order (none if it has none or they were not loaded)."""
        return self.points.get(run_id, ())


def load_study(session: Session, study: Study, point_statuses: Optional[Collection[str]] = None,
               ensembles: bool = True, trials: bool = True, episodes: bool = False) -> StudyRecords:
    """A study's records, loaded once: every run; the points of the runs in ``point_statuses`` (every run's by
    default, none for an empty collection); the ensembles, the tuning runs, the training episodes if asked."""
    spec = StoredSpec.of(study)
    points = {} if point_statuses is not None and not point_statuses else \
        load_points(session, RunQuery(study.id, point_statuses))
    return StudyRecords(
        spec=spec, runs=tuple(load_runs(session, RunQuery(study.id))), points=points,
        ensembles=load_ensembles(session, study.id) if ensembles else {},
        trials=tuple(load_trials(session, study.id)) if trials and spec.is_tuning else (),
        episodes=tuple(load_episodes(session, RunQuery(study.id))) if episodes else ())


def run_performances(runs: Sequence[RunRecord], points: Mapping[int, Sequence[PointRecord]],
                     window: int) -> list[RunPerf]:
    """Every done run with its performance (:func:`wqe.measure.performance` over its last ``window`` tests)."""
    return [RunPerf(r.id, r.env, r.group, r.aggregation, r.mode, r.seed, r.replicate,
                    performance(points.get(r.id, ()), window)) for r in runs if r.status == RunStatus.done]


def load_performances(session: Session, study: Study) -> list[RunPerf]:
    """The study's done runs with their performances, loading only those runs and their points."""
    done = RunQuery(study.id, DONE)
    return run_performances(load_runs(session, done), load_points(session, done), StoredSpec.of(study).metric_window)
