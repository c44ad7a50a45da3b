"""A study's progress, one definition for the terminal and the dashboard: run counts, steps, ETA, failures.

The ETA divides the steps left by the current throughput: the sum over running runs of the steps each has
done since its worker claimed it. It needs no history, so the dashboard (stateless) and ``study run``
(which polls) give the same number, and a study resumed days later is not judged by its idle time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timezone

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from wqe.store.models import Run, Study
from wqe.vocab import RunStatus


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


def _aware(t: datetime) -> datetime:
    return t if t.tzinfo is not None else t.replace(tzinfo=timezone.utc)  # SQLite hands back naive datetimes


def counts(session: Session, study_id: int) -> dict[str, int]:
    """Runs per state for a study, plus the total."""
    rows = session.execute(select(Run.status, func.count()).where(Run.study_id == study_id).group_by(Run.status)).all()
    out = {s.value: 0 for s in RunStatus}
    out.update({str(s): int(n) for s, n in rows})
    out["total"] = sum(out[s.value] for s in RunStatus)
    return out


def study_status(session: Session, study: Study, now: datetime | None = None, failed_limit: int = 100) -> StudyStatus:
    """Counts, steps done of steps total, current steps/s, ETA and the failed runs of ``study``."""
    now = _aware(now or datetime.now(timezone.utc))
    c = counts(session, study.id)
    steps_total = int(session.scalar(select(func.coalesce(func.sum(Run.steps_total), 0)).where(
        Run.study_id == study.id)))
    finished = int(session.scalar(select(func.coalesce(func.sum(Run.steps_total), 0)).where(
        Run.study_id == study.id, Run.status.in_((RunStatus.done, RunStatus.failed)))))
    running = session.execute(select(Run.progress_step, Run.started_at).where(
        Run.study_id == study.id, Run.status == RunStatus.running)).all()
    steps_done = finished + sum(int(p or 0) for p, _ in running)
    rate = sum(p / (now - _aware(t)).total_seconds() for p, t in running
               if p and t is not None and (now - _aware(t)).total_seconds() > 0)
    left = steps_total - steps_done
    eta = left / rate if rate > 0 and left > 0 else (0.0 if left <= 0 else None)
    started = session.scalar(select(func.min(Run.started_at)).where(Run.study_id == study.id))
    failed = [FailedRun(r.id, r.env, r.group_name, r.aggregation, r.mode, r.seed, r.error)
              for r in session.scalars(select(Run).where(Run.study_id == study.id, Run.status == RunStatus.failed)
                                       .order_by(Run.id).limit(failed_limit))]
    return StudyStatus(name=study.name, spec=study.spec_name, description=study.spec.get("description", ""),
                       created_at=_aware(study.created_at).isoformat(),
                       started_at=_aware(started).isoformat() if started else None, runs=c, steps_done=steps_done,
                       steps_total=steps_total, steps_per_second=rate if running else None, eta_seconds=eta,
                       failed=failed)
