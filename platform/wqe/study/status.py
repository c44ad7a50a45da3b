"""A study's progress, one definition for the terminal and the dashboard: run counts, steps, ETA, failures.

For a tuning study the totals are those of the runs queued so far (its tuners queue more as trials end),
and a pruned trial counts the steps it trained. The ETA divides the steps left by the current throughput: the sum over running runs of the steps each has
done since its worker claimed it. It needs no history, so the dashboard (stateless) and ``study run``
(which polls) give the same number, and a study resumed days later is not judged by its idle time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import Integer, func, select
from sqlalchemy.orm import Session

from wqe.store.models import Run, Study, Tuner, TuningRun
from wqe.stored_spec import ENSEMBLES, StoredSpec
from wqe.vocab import RETRAIN, TRIAL, RunStatus


@dataclass
class FailedRun:
    """A failed run and its one-line error."""

    run_id: int
    env: str
    group: str
    aggregation: str
    mode: str
    seed: int
    error: str | None


@dataclass
class TunerProgress:
    """A tuner of a tuning study: its seeds (streams), how many are finished, its trials by what was told."""

    tuner: str
    seeds: int
    finished: int
    trials: int  # trials per seed (the budget)
    queued: int  # trials queued so far over all seeds
    complete: int
    pruned: int
    failed: int
    retrains: int


@dataclass
class StudyStatus:
    """Where a study stands."""

    name: str
    spec: str
    description: str
    created_at: str
    started_at: str | None
    runs: dict[str, int]
    steps_done: int
    steps_total: int
    steps_per_second: float | None
    eta_seconds: float | None
    failed: list[FailedRun] = field(default_factory=list)
    tuners: list[TunerProgress] = field(default_factory=list)
    kind: str = ENSEMBLES  # the spec's kind: ensembles | tuning


def _tally(rows: list[tuple[str, int]]) -> dict[str, int]:
    """Runs per state from (status, count) rows: every state present (0 if none), plus the total."""
    out = {s.value: 0 for s in RunStatus}
    out.update({str(s): int(n) for s, n in rows})
    out["total"] = sum(out[s.value] for s in RunStatus)
    return out


def counts(session: Session, study_id: int) -> dict[str, int]:
    """Runs per state for a study, plus the total."""
    return _tally(session.execute(select(Run.status, func.count()).where(Run.study_id == study_id)
                                  .group_by(Run.status)).all())


def coverage(session: Session, study: Study) -> list[dict[str, Any]]:
    """Runs per state in every cell (env, group, aggregation, mode) of the study: what the tables are made of."""
    cells: dict[tuple[str, str, str, str], list[tuple[str, int]]] = {}
    for env, group, agg, mode, status, n in session.execute(
            select(Run.env, Run.group_name, Run.aggregation, Run.mode, Run.status, func.count())
            .where(Run.study_id == study.id).group_by(Run.env, Run.group_name, Run.aggregation, Run.mode, Run.status)):
        cells.setdefault((env, group, agg, mode), []).append((status, n))
    return [dict(env=e, group=g, aggregation=a, mode=m, **_tally(cells[(e, g, a, m)]))
            for e, g, a, m in sorted(cells)]


def tuner_progress(session: Session, study: Study) -> list[TunerProgress]:
    """Each tuner's progress (empty for a study that is not a tuning study)."""
    spec = StoredSpec.of(study)
    if not spec.is_tuning or spec.tuning is None:
        return []
    out = []
    streams = session.execute(select(Tuner.tuner, func.count(), func.sum(func.cast(Tuner.finished, Integer)))
                              .where(Tuner.study_id == study.id).group_by(Tuner.tuner)).all()
    told = session.execute(select(Tuner.tuner, TuningRun.role, TuningRun.state, func.count()).join(
        TuningRun, TuningRun.tuner_id == Tuner.id).where(Tuner.study_id == study.id).group_by(
        Tuner.tuner, TuningRun.role, TuningRun.state)).all()
    order = list(spec.tuning.tuners)
    for tuner, n, finished in sorted(streams, key=lambda r: order.index(r[0]) if r[0] in order else len(order)):
        by = {(role, state): int(c) for t, role, state, c in told if t == tuner}
        out.append(TunerProgress(tuner, int(n), int(finished or 0), spec.tuning.trials,
                                 sum(c for (role, _), c in by.items() if role == TRIAL),
                                 by.get((TRIAL, "complete"), 0), by.get((TRIAL, "pruned"), 0),
                                 by.get((TRIAL, "failed"), 0), by.get((RETRAIN, RETRAIN), 0)))
    return out


def study_status(session: Session, study: Study, now: datetime | None = None, failed_limit: int = 100) -> StudyStatus:
    """Counts, steps done of steps total, current steps/s, ETA and the failed runs of ``study``."""
    now = now or datetime.now(timezone.utc)
    by_status = session.execute(select(Run.status, func.count(), func.coalesce(func.sum(Run.steps_total), 0))
                                .where(Run.study_id == study.id).group_by(Run.status)).all()  # one query
    c = _tally([(s, n) for s, n, _ in by_status])
    steps_total = sum(int(t) for _, _, t in by_status)
    finished = sum(int(t) for s, _, t in by_status if s in (RunStatus.done, RunStatus.failed))
    # A pruned trial stopped early: the steps it trained count as done, the rest never will be.
    pruned = session.execute(select(func.coalesce(func.sum(Run.progress_step), 0), func.coalesce(
        func.sum(Run.steps_total), 0)).where(Run.study_id == study.id, Run.status == RunStatus.pruned)).one()
    finished += int(pruned[0])
    steps_total_pruned_cut = int(pruned[1]) - int(pruned[0])
    running = session.execute(select(Run.progress_step, Run.started_at).where(
        Run.study_id == study.id, Run.status == RunStatus.running)).all()
    steps_done = finished + sum(int(p or 0) for p, _ in running)
    rate = sum(p / (now - t).total_seconds() for p, t in running
               if p and t is not None and (now - t).total_seconds() > 0)
    steps_total -= steps_total_pruned_cut
    left = steps_total - steps_done
    eta = left / rate if rate > 0 and left > 0 else (0.0 if left <= 0 else None)
    started = session.scalar(select(func.min(Run.started_at)).where(Run.study_id == study.id))
    failed = [FailedRun(r.id, r.env, r.group_name, r.aggregation, r.mode, r.seed, r.error)
              for r in session.scalars(select(Run).where(Run.study_id == study.id, Run.status == RunStatus.failed)
                                       .order_by(Run.id).limit(failed_limit))]
    spec = StoredSpec.of(study)
    return StudyStatus(name=study.name, spec=study.spec_name, description=spec.description,
                       created_at=study.created_at.isoformat(),
                       started_at=started.isoformat() if started else None, runs=c, steps_done=steps_done,
                       steps_total=steps_total, steps_per_second=rate if running else None, eta_seconds=eta,
                       failed=failed, tuners=tuner_progress(session, study),
                       kind=spec.kind)
