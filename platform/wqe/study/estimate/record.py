"""A study's recorded estimate (``wqe_estimates``): written by ``study create``, read by the dashboard.

Torch-free: the dashboard imports it. ``platform study estimate`` itself records nothing.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.store.models import StudyEstimate
from wqe.study.estimate.model import Estimate


def record_estimate(session: Session, study_id: int, est: Estimate) -> StudyEstimate:
    """Store ``est`` as study ``study_id``'s estimate, with the machine it was measured on; commits."""
    row = StudyEstimate(study_id=study_id, cpu_model=est.machine.cpu_model[:200],
                        cpu_capability=est.machine.cpu_capability[:50], device=est.machine.device[:200],
                        workers=est.workers, pack=est.pack, runs=est.runs, pilot_seconds=est.pilot_seconds,
                        cpu_hours=est.cpu_hours, wall_seconds=est.wall_seconds, peak_memory_mb=est.peak_memory_mb,
                        checkpoint_mb=est.checkpoint_mb)
    session.add(row)
    session.commit()
    return row


def latest_estimate(session: Session, study_id: int) -> StudyEstimate | None:
    """Study ``study_id``'s latest recorded estimate, or None."""
    return session.scalars(select(StudyEstimate).where(StudyEstimate.study_id == study_id)
                           .order_by(StudyEstimate.id.desc()).limit(1)).first()
