"""The trial watch inside a worker: divergence and pruning of a tuning trial, checked after each test point.

A trial whose member diverged (a non-finite TD error once training has begun) stops there and is recorded as
failed, so it is told FAIL; a trial with a pruner reports its running performance (the mean of its last
``metric_window`` tests so far) at that environment step and asks ``should_prune``; a pruned run stops there
(its pack-mates go on), is stored as ``pruned`` with the steps it spent, and is told PRUNED.
"""

from __future__ import annotations

import logging
import math
from typing import Any, NamedTuple, Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

import wqe.study.tuning.adapter as adapter
from wqe.measure import performance
from wqe.store.models import Study, TestPoint, Tuner, TuningRun
from wqe.study.spec import StudySpec, validate_spec
from wqe.vocab import TRIAL

log = logging.getLogger(__name__)


class _Point(NamedTuple):
    step: int
    ret: float


class TrialWatch:
    """A trial run's watch inside its worker, called after each of its test points.

    Divergence: a non-finite mean |TD error| once training has begun (after the member's observation steps)
    stops the run as failed (``stop_error``): its member diverged, and the trial is told FAIL. Pruning (a
    tuner with a pruner): the running performance (the mean of the last ``metric_window`` tests so far) is
    reported to Optuna at that environment step, and ``should_prune`` may stop the run (``stop_run``). The
    database being away does not stop training: a report that fails is logged and skipped."""

    def __init__(self, url: str, optuna_study: str, trial_id: int | None, number: int, pruner: Any, window: int,
                 observation_steps: int, earlier: Sequence[tuple[int, float]] = ()) -> None:
        self.url, self.optuna_study, self.trial_id, self.pruner, self.window = url, optuna_study, trial_id, pruner, window
        self.number = number
        self.observation_steps = observation_steps
        self.points = [_Point(step, ret) for step, ret in earlier]
        self.stop_run = False
        self.stop_error: str | None = None
        self._trial = None

    def _get(self):  # noqa: ANN202 - an Optuna trial, opened once (again after a failed report)
        if self._trial is None:
            self._trial = adapter.open_trial(self.url, self.optuna_study, self.trial_id, self.pruner)
        return self._trial

    def on_test(self, point: Any) -> None:
        """Check the trial for divergence, report its performance so far (after step 0) and decide whether it
        stops here."""
        self.points.append(_Point(point.step, point.ret))
        if point.step > self.observation_steps and not all(
                isinstance(x, (int, float)) and math.isfinite(x) for x in point.mean_abs_td):
            self.stop_run = True
            self.stop_error = (f"the member diverged: a non-finite TD error at step {point.step} (trial "
                               f"{self.number} of {self.optuna_study} is told failed)")
            log.warning("%s", self.stop_error)
            return
        if point.step == 0 or self.pruner is None:
            return
        value = performance(self.points, self.window)
        if not math.isfinite(value):
            return
        try:
            self.stop_run = adapter.report(self._get(), value, point.step)
        except Exception as err:  # noqa: BLE001 - pruning is an optimisation: never a reason to lose the run
            log.warning("trial %d of %s: pruning skipped at step %d: %s", self.number, self.optuna_study,
                        point.step, str(err).splitlines()[0] if str(err) else type(err).__name__)
            self._trial = None
            return
        if self.stop_run:
            log.info("trial %d of %s pruned at step %d (running performance %.4g)", self.number,
                     self.optuna_study, point.step, value)


def watches_for(session: Session, run_ids: Sequence[int], earlier: dict[int, Sequence[tuple[int, float]]]
                ) -> dict[int, TrialWatch]:
    """A :class:`TrialWatch` for each of ``run_ids`` that is a tuning trial (with its tuner's pruner, if any)."""
    rows = session.execute(select(TuningRun.run_id, TuningRun.optuna_trial_id, TuningRun.number, TuningRun.params,
                                  Tuner.tuner, Tuner.optuna_study, Tuner.study_id)
                           .join(Tuner, Tuner.id == TuningRun.tuner_id)
                           .where(TuningRun.run_id.in_(list(run_ids)), TuningRun.role == TRIAL)).all()
    out: dict[int, TrialWatch] = {}
    specs: dict[int, StudySpec] = {}
    for run_id, trial_id, number, params, tuner, name, study_id in rows:
        if study_id not in specs:
            specs[study_id] = validate_spec(session.get(Study, study_id).spec, "stored tuning spec", imports=False)
        spec = specs[study_id]
        with_pruner = adapter.split_tuner(tuner)[1] is not None and trial_id is not None
        pruner = adapter.make_pruner(tuner, spec) if with_pruner else None
        out[run_id] = TrialWatch(adapter.storage_url(session), name, trial_id, number, pruner, spec.metric_window,
                                 int(params.get("observation_steps", 1000)), earlier.get(run_id, ()))
    return out


def test_returns(session: Session, run_id: int) -> list[tuple[int, float]]:
    """A run's stored test points as (step, return) pairs, in order."""
    return [(tp.step, tp.ret) for tp in session.scalars(select(TestPoint).where(TestPoint.run_id == run_id)
                                                         .order_by(TestPoint.idx))]
