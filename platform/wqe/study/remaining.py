"""What is left of a study's work: one rule for every worker, pool, executor and the CLI.

Work is left while a run is pending or a tuner stream can still queue runs (its next trials come when the last
ones are told, so a tuning study with nothing pending may still have work coming).
"""

from __future__ import annotations

from typing import Sequence

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from wqe.store.models import Run
from wqe.study import queue, tuning
from wqe.vocab import RunStatus


def work_left(session: Session, study_ids: Sequence[int] | None = None) -> bool:
    """Whether a worker could still get a run of ``study_ids`` (or of any study): one pending, or to come."""
    return bool(queue.pending_count(session, study_ids)) or tuning.in_progress(session, study_ids)


def open_runs(session: Session, study_ids: Sequence[int] | None = None) -> int:
    """Runs not yet over (pending, or running anywhere), plus one while a tuner may queue more."""
    q = select(func.count()).select_from(Run).where(Run.status.in_([RunStatus.pending, RunStatus.running]))
    if study_ids is not None:
        q = q.where(Run.study_id.in_(list(study_ids)))
    # A tuning stream still to queue runs counts as open: its next trials come when the last are told.
    return int(session.scalar(q)) + int(tuning.in_progress(session, study_ids))


def expected_runs(session: Session, study_id: int, parallel: int) -> int:
    """Runs a study's workers can expect now: its pending runs, or, while its tuner streams are open, at least a
    batch of ``parallel`` trials per open stream (each keeps one batch in flight)."""
    pending = queue.pending_count(session, [study_id])
    streams = tuning.open_streams(session, [study_id])
    return max(pending, streams * parallel) if streams else pending


def pack_size(asked: int, expected: int, workers: int) -> int:
    """Runs per pack: as asked, but no more than an even share of the expected runs (ceil), so that no worker
    idles while another holds a big pack."""
    return max(1, min(asked, -(-expected // max(1, workers))))
