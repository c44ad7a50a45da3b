"""The store's tables (SQLAlchemy 2.x): studies, ensembles, members, runs (jobs), and per-run series.

Series rows are keyed by (run, index), so a retried run can never double-count a point: a new attempt first
deletes the old attempt's rows, and the primary key rejects a duplicate within an attempt.
"""

from __future__ import annotations

import secrets
from datetime import datetime, timezone
from typing import Any, Optional

from sqlalchemy import (JSON, Boolean, DateTime, Float, ForeignKey, Index, Integer, LargeBinary, String, Text, TypeDecorator,
                        text)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from wqe.vocab import RunStatus

class UTCDateTime(TypeDecorator):
    """A timezone-aware UTC timestamp on every database: SQLite hands back naive datetimes, so they get UTC here,
    once, instead of at every place that compares or prints one."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: Optional[datetime], dialect: Any) -> Optional[datetime]:
        """Store UTC: SQLite keeps the wall time without its zone, so an aware value in another zone (one read
        back from PostgreSQL in a non-UTC session, say) is converted first."""
        return value.astimezone(timezone.utc) if value is not None and value.tzinfo is not None else value

    def process_result_value(self, value: Optional[datetime], dialect: Any) -> Optional[datetime]:
        """Attach UTC to a naive value read back."""
        return value.replace(tzinfo=timezone.utc) if value is not None and value.tzinfo is None else value


def checkpoint_key() -> bytes:
    """A new study's checkpoint key: 32 random bytes (HMAC-SHA256 of its runs' checkpoint files)."""
    return secrets.token_bytes(32)


def utcnow() -> datetime:
    """Timezone-aware now, stored as UTC."""
    return datetime.now(timezone.utc)


class Base(DeclarativeBase):
    """Declarative base of every wqe table."""

    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class Study(Base):
    """A named study: its spec as written, the resolved spec, and any command-line overrides."""

    # wqe_ prefixed: Optuna's own tables (tuning studies keep them on the same URL) include a "studies".
    __tablename__ = "wqe_studies"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    spec_name: Mapped[str] = mapped_column(String(200))
    spec_text: Mapped[str] = mapped_column(Text)
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)
    overrides: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: The key its runs' checkpoint files are authenticated with (``wqe.rl.checkpoint``): it lives here, not in
    #: the checkpoint folder, so a file written into the folder by anyone else is refused unread. Never shown.
    checkpoint_key: Mapped[Optional[bytes]] = mapped_column(LargeBinary(), nullable=True, default=checkpoint_key)
    ensembles: Mapped[list["Ensemble"]] = relationship(back_populates="study", cascade="all, delete-orphan")


class Ensemble(Base):
    """One ensemble of a study: a preset group or one random draw, for one env."""

    __tablename__ = "ensembles"
    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("wqe_studies.id", ondelete="CASCADE"), index=True)
    env: Mapped[str] = mapped_column(String(100))
    group_name: Mapped[str] = mapped_column(String(100))
    study: Mapped[Study] = relationship(back_populates="ensembles")
    members: Mapped[list["Member"]] = relationship(back_populates="ensemble", order_by="Member.position",
                                                   cascade="all, delete-orphan")


class Member(Base):
    """One member's full resolved config, so a study is self-describing and re-runnable."""

    __tablename__ = "members"
    id: Mapped[int] = mapped_column(primary_key=True)
    ensemble_id: Mapped[int] = mapped_column(ForeignKey("ensembles.id", ondelete="CASCADE"), index=True)
    position: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    ensemble: Mapped[Ensemble] = relationship(back_populates="members")


class Run(Base):
    """One training run of one ensemble in one cell (env, group, aggregation, mode) with one seed: a job."""

    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("wqe_studies.id", ondelete="CASCADE"))
    ensemble_id: Mapped[int] = mapped_column(ForeignKey("ensembles.id", ondelete="CASCADE"))
    env: Mapped[str] = mapped_column(String(100))
    group_name: Mapped[str] = mapped_column(String(100))
    #: A label of :func:`wqe.vocab.variants` (strategy and factor levels), at most wqe.vocab.AGGREGATION_MAX long.
    aggregation: Mapped[str] = mapped_column(String(200))
    mode: Mapped[str] = mapped_column(String(20))
    seed: Mapped[int] = mapped_column(Integer)
    replicate: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(20), default=RunStatus.pending.value)  # a wqe.vocab.RunStatus
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker: Mapped[Optional[str]] = mapped_column(String(200), nullable=True)
    lease_expires: Mapped[Optional[datetime]] = mapped_column(UTCDateTime(), nullable=True)
    started_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime(), nullable=True)
    finished_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime(), nullable=True)
    progress_step: Mapped[int] = mapped_column(Integer, default=0)
    steps_total: Mapped[int] = mapped_column(Integer)
    performance: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    error: Mapped[Optional[str]] = mapped_column(Text, nullable=True)
    #: Seconds of one single-threaded worker process the run took, its pack's time shared equally among the
    #: pack's runs (a tuning study's compute cost); None for runs that ended before schema 0003.
    compute_seconds: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    #: The precision its matrix products used (``fp32``/``bf16``: what ``"auto"`` resolved to on the machine that
    #: trained it, ``wqe.rl.precision``), stored when it ends; None before it ends or if it ended before 0007.
    precision: Mapped[Optional[str]] = mapped_column(String(10), nullable=True)
    __table_args__ = (Index("ix_runs_study_status", "study_id", "status"),)


class EpisodeReturn(Base):
    """One training episode's return."""

    __tablename__ = "episode_returns"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    episode: Mapped[int] = mapped_column(Integer, primary_key=True)
    step: Mapped[int] = mapped_column(Integer)
    ret: Mapped[float] = mapped_column(Float)


class TestPoint(Base):
    """One greedy test episode: return, W, action-choice counts, mean |TD| per critic."""

    __test__ = False  # not a pytest class

    __tablename__ = "test_points"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    idx: Mapped[int] = mapped_column(Integer, primary_key=True)
    step: Mapped[int] = mapped_column(Integer)
    episode: Mapped[int] = mapped_column(Integer)
    ret: Mapped[float] = mapped_column(Float)
    weights: Mapped[list[Any]] = mapped_column(JSON)
    choices: Mapped[list[Any]] = mapped_column(JSON)
    mean_abs_td: Mapped[list[Any]] = mapped_column(JSON)


class Tuner(Base):
    """One tuner stream of a tuning study: a sampler (and pruner) with one seed, driving one Optuna study.

    ``lock_owner``/``lock_until`` are a lease on the stream: whoever holds it asks and tells for it, so a
    trial is never asked or told twice, and a holder that dies lets go when the lease runs out."""

    __tablename__ = "wqe_tuners"
    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("wqe_studies.id", ondelete="CASCADE"), index=True)
    tuner: Mapped[str] = mapped_column(String(100))
    seed: Mapped[int] = mapped_column(Integer)
    optuna_study: Mapped[str] = mapped_column(String(400), unique=True)
    lock_owner: Mapped[Optional[str]] = mapped_column(String(200), nullable=True)
    lock_until: Mapped[Optional[datetime]] = mapped_column(UTCDateTime(), nullable=True)
    finished: Mapped[bool] = mapped_column(Boolean, default=False)
    note: Mapped[Optional[str]] = mapped_column(Text, nullable=True)


class TuningRun(Base):
    """A run of a tuning study: one trial of a tuner stream, or one fresh-seed retrain of its best trial.

    ``state`` is what was told to Optuna: ``running`` (not yet), ``complete``, ``pruned`` or ``failed``;
    retrains are never told. ``steps``: the environment steps the run spent (a pruned trial stops early)."""

    __tablename__ = "wqe_tuning_runs"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    tuner_id: Mapped[int] = mapped_column(ForeignKey("wqe_tuners.id", ondelete="CASCADE"), index=True)
    role: Mapped[str] = mapped_column(String(20))  # trial | retrain
    number: Mapped[int] = mapped_column(Integer)  # the Optuna trial number (a retrain: its best trial's)
    optuna_trial_id: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    state: Mapped[str] = mapped_column(String(20), default="running")
    value: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    steps: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # A trial is queued once: the database refuses a second run for one trial number of one stream.
    __table_args__ = (Index("uq_wqe_tuning_runs_trial", "tuner_id", "number", unique=True,
                            sqlite_where=text("role = 'trial'"), postgresql_where=text("role = 'trial'")),)


class StudyEstimate(Base):
    """A study's cost as ``platform study create`` estimated it (``wqe.study.estimate``): CPU-hours, wall time on
    ``workers`` workers, peak memory per worker and checkpoint disk at the peak, with the machine it was
    measured on and when. The dashboard shows the latest beside the ETA."""

    __tablename__ = "wqe_estimates"
    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("wqe_studies.id", ondelete="CASCADE"), index=True)
    measured_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    cpu_model: Mapped[str] = mapped_column(String(200))
    cpu_capability: Mapped[str] = mapped_column(String(50))  # torch.backends.cpu.get_cpu_capability()
    device: Mapped[str] = mapped_column(String(200))
    workers: Mapped[int] = mapped_column(Integer)
    pack: Mapped[int] = mapped_column(Integer)
    runs: Mapped[int] = mapped_column(Integer)  # the runs it counted (a tuning study's to come included)
    pilot_seconds: Mapped[float] = mapped_column(Float)
    cpu_hours: Mapped[float] = mapped_column(Float)
    wall_seconds: Mapped[float] = mapped_column(Float)
    peak_memory_mb: Mapped[float] = mapped_column(Float)
    checkpoint_mb: Mapped[float] = mapped_column(Float)
