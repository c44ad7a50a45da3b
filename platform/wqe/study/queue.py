"""The job queue in the store: claim runs atomically, lease, resume, finish, release, reap, count.

A claim is a conditional UPDATE (``... WHERE id = :id AND status = 'pending'``) that exactly one worker can
win, on any database. A claim is a lease: the worker renews ``lease_expires`` while it trains; the reaper puts
runs whose lease expired (or whose local worker process is dead) back in the queue, up to ``max_attempts``,
after which the run fails with the reason. No function here commits: the caller's transaction
(:func:`wqe.study.txn.transaction`) does, so a claim and what the caller records with it commit together.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from datetime import datetime
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from wqe.rl.config import PER_RUN_FIELDS
from wqe.store.models import EpisodeReturn, Member, Run, Study, TestPoint, utcnow
from wqe.study.errors import QueueError
from wqe.study.lease import (LEASE_SECONDS, RUN_LEASE, env_number, lease_seconds, local_pid, or_default,
                             stop_grace_seconds)
from wqe.vocab import RunStatus

__all__ = ["LEASE_SECONDS", "MAX_ATTEMPTS", "Claim", "QueueError", "check_settings", "claim", "claim_pack", "finish",
           "candidates", "get_study", "mixable_key", "pack_mates", "packable", "pending_count", "reap", "release", "renew", "resume_at"]
DEFAULT_MAX_ATTEMPTS = 3


def max_attempts(environ: Mapping[str, str] | None = None) -> int:
    """``WQE_MAX_ATTEMPTS``: a run's tries before it fails (default 3, at least 1), or a ConfigError."""
    return int(env_number("WQE_MAX_ATTEMPTS", DEFAULT_MAX_ATTEMPTS, 1, integer=True, environ=environ))


def check_settings(environ: Mapping[str, str] | None = None) -> None:
    """Raise a ConfigError (one line, naming the variable) for a bad ``WQE_LEASE_SECONDS``, ``WQE_MAX_ATTEMPTS`` or
    ``WQE_STOP_GRACE_SECONDS``: the command line calls it first, since importing falls back to the defaults."""
    lease_seconds(environ)
    max_attempts(environ)
    stop_grace_seconds(environ)


MAX_ATTEMPTS = or_default(max_attempts, DEFAULT_MAX_ATTEMPTS)  # check_settings says why, at the command line
#: Conditional-update rounds a claim tries before it gives up for now (only lost races use more than one).
CLAIM_ROUNDS = 20
log = logging.getLogger(__name__)


def get_study(session: Session, name: str) -> Study:
    """The study called ``name``, or a QueueError listing the known ones."""
    study = session.scalar(select(Study).where(Study.name == name))
    if study is None:
        known = session.scalars(select(Study.name).order_by(Study.id)).all()
        raise QueueError(f"no study {name!r} in this database (studies: {', '.join(known) or 'none'})")
    return study


@dataclass
class Claim:
    """A run this worker holds, with the attempt number that owns its series."""

    run_id: int
    attempt: int


def _attempt(c: Claim) -> tuple:
    """Besides the owner, what makes the run still ours: the same attempt, still running."""
    return (Run.attempts == c.attempt, Run.status == RunStatus.running)


def _holds(c: Claim, worker: str) -> tuple:
    """The conditions under which ``worker`` still holds claim ``c``."""
    return (Run.id == c.run_id, Run.worker == worker, *_attempt(c))


def packable(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two run configs of one ensemble can train in one lockstep pack (the members are the same, so
    only the run config can differ: :data:`wqe.rl.config.PER_RUN_FIELDS`, as ``wqe.rl.packing.pack_key`` checks)."""
    return {k: v for k, v in a.items() if k not in PER_RUN_FIELDS} == \
        {k: v for k, v in b.items() if k not in PER_RUN_FIELDS}


def mixable_key(config: dict[str, Any], members: Sequence[Any]) -> Any:
    """``wqe.rl.packing.pack_key`` of a run config and its ensemble's members (``MemberConfig``s), or None if the config
    no longer validates here (such a run never packs with others: it fails on its own when claimed alone)."""
    from wqe.rl.config import TrainConfig
    from wqe.rl.packing import pack_key

    try:
        return pack_key(TrainConfig(**config), members)
    except Exception:  # noqa: BLE001 - an unloadable config never packs with others
        return None


def _mixable_key(session: Session, config: dict[str, Any], ensemble_id: int,
                 cache: dict[int, list[Any]]) -> tuple | None:
    """:func:`mixable_key` of a stored run (its members loaded once per ensemble)."""
    from wqe.rl.config import MemberConfig

    if ensemble_id not in cache:
        cache[ensemble_id] = [MemberConfig(**m.config) for m in session.scalars(
            select(Member).where(Member.ensemble_id == ensemble_id).order_by(Member.position))]
    return mixable_key(config, cache[ensemble_id])


def candidates(size: int) -> int:
    """How many pending runs (of the first run's ensemble, and of other ensembles) a claim of ``size`` looks at
    for pack-mates: enough for a full pack when some do not pack."""
    return 4 * size


def pack_mates(first: Mapping[str, Any], same: Iterable[Mapping[str, Any]], others: Callable[[], Iterable[Any]],
               size: int, key: Callable[[Any], Any]) -> list[Any]:
    """The ids of the pack a claim of ``size`` forms around the oldest pending run ``first`` (a row with ``id``
    and ``config``): ``first``, then runs of its ensemble (``same``, oldest first) that are :func:`packable` with
    it, then, while the pack is not full and ``key(first)`` is a DDPG key, runs of other ensembles (``others()``,
    asked only then, oldest first) whose ``key`` equals it. ``key(row)``: the row's :func:`mixable_key`. The
    queue (:func:`claim_pack`) and the estimate's simulation of it (``wqe.study.estimate``) both form packs here."""
    ids = [first["id"]]
    if size > 1:
        ids += [r["id"] for r in same if packable(r["config"], first["config"])][:size - 1]
    if len(ids) < size:
        k = key(first)
        if k is not None and k.algo == "ddpg":
            ids += [r["id"] for r in others() if key(r) == k][:size - len(ids)]
    return ids


def claim(session: Session, worker: str, study_ids: list[int] | None = None) -> Claim | None:
    """Atomically take the oldest pending run (of ``study_ids``, or of any study); None if there is none."""
    claims = claim_pack(session, worker, study_ids, 1)
    return claims[0] if claims else None


def claim_pack(session: Session, worker: str, study_ids: list[int] | None = None, size: int = 1) -> list[Claim]:
    """Atomically take the oldest pending run and up to ``size - 1`` pending runs that can train with it.

    Pack-mates are first runs of the same ensemble (same members, so same shapes) whose configs differ only
    in :data:`PER_RUN_FIELDS`: a cell's seeds, and the ensemble's other aggregations and modes. If those do
    not fill the pack, pending runs of other ensembles (of ``study_ids``) with the same ``wqe.rl.packing.pack_key``
    fill it: DDPG ensembles with as many members and the same smallest minibatch, such as a random-ensemble
    study's draws, which then train in one process (``EnsemblePack`` stacks their shared shapes).
    PostgreSQL: ``SELECT ... FOR UPDATE SKIP LOCKED``, so concurrent workers pick different rows without
    waiting. SQLite: the transaction starts with ``BEGIN IMMEDIATE`` (one writer at a time, briefly). Both
    then update each row conditionally, which stays correct on any other database too. Returns [] when
    nothing is pending. The caller commits (the claim holds SQLite's write lock until then).
    """
    dialect = session.get_bind().dialect.name
    for _ in range(CLAIM_ROUNDS):
        if dialect == "sqlite":
            session.connection(execution_options={"sqlite_immediate": True})
        q = select(Run.id, Run.ensemble_id, Run.config).where(Run.status == RunStatus.pending).order_by(Run.id).limit(1)
        if study_ids is not None:
            q = q.where(Run.study_id.in_(study_ids))
        if dialect == "postgresql":
            q = q.with_for_update(skip_locked=True)
        first = session.execute(q).first()
        if first is None:
            session.rollback()
            return []
        cache: dict[int, list[Any]] = {}

        def key(row: Any) -> Any:
            return _mixable_key(session, row["config"], row["ensemble_id"], cache)

        def same() -> list[Any]:
            q = select(Run.id, Run.config).where(Run.status == RunStatus.pending, Run.ensemble_id == first.ensemble_id,
                                                 Run.id != first.id).order_by(Run.id).limit(candidates(size))
            if dialect == "postgresql":
                q = q.with_for_update(skip_locked=True)
            return [r._mapping for r in session.execute(q)]

        def others() -> list[Any]:
            q = select(Run.id, Run.ensemble_id, Run.config).where(
                Run.status == RunStatus.pending, Run.ensemble_id != first.ensemble_id).order_by(Run.id).limit(
                candidates(size))
            if study_ids is not None:
                q = q.where(Run.study_id.in_(study_ids))
            if dialect == "postgresql":
                q = q.with_for_update(skip_locked=True)
            return [r._mapping for r in session.execute(q)]

        ids = pack_mates(first._mapping, same() if size > 1 else (), others, size, key)
        now = utcnow()
        won = []
        for run_id in ids:
            if RUN_LEASE.grant(session, run_id, worker, Run.status == RunStatus.pending, now=now,
                               status=RunStatus.running, attempts=Run.attempts + 1, started_at=now, progress_step=0,
                               error=None):
                won.append(run_id)
        if won:
            break
        session.rollback()  # another worker won them (only possible without row locks); try again
    else:
        return []
    attempts = dict(session.execute(select(Run.id, Run.attempts).where(Run.id.in_(won))).all())
    # What an earlier attempt stored stays until the worker knows where the run resumes (:func:`resume_at`).
    return [Claim(run_id, int(attempts[run_id])) for run_id in won]


def resume_at(session: Session, c: Claim, worker: str, episodes: int = 0, tests: int = 0,
              step: int = 0) -> bool | None:
    """Keep a claimed run's first ``episodes`` training episodes and first ``tests`` test points (what its
    checkpoint holds; 0 and 0 for a clean start) and drop every later point an earlier attempt stored, so a
    resumed run's points are replaced, never duplicated. True if so; None if the store does not hold all the
    points the checkpoint covers (a checkpoint ahead of the database: then every point is dropped and the run
    must start clean); False (nothing changed) if the run is not ours."""
    res = session.execute(update(Run).where(*_holds(c, worker)).values(progress_step=step))
    if res.rowcount != 1:
        return False
    held = (session.scalar(select(func.count()).select_from(EpisodeReturn).where(
                EpisodeReturn.run_id == c.run_id, EpisodeReturn.episode <= episodes)),
            session.scalar(select(func.count()).select_from(TestPoint).where(
                TestPoint.run_id == c.run_id, TestPoint.idx < tests)))
    whole = held == (episodes, tests)
    if not whole:
        episodes = tests = 0
        session.execute(update(Run).where(Run.id == c.run_id).values(progress_step=0))
    session.execute(delete(EpisodeReturn).where(EpisodeReturn.run_id == c.run_id, EpisodeReturn.episode > episodes))
    session.execute(delete(TestPoint).where(TestPoint.run_id == c.run_id, TestPoint.idx >= tests))
    return True if whole else None


def renew(session: Session, c: Claim, worker: str, progress_step: int | None = None) -> bool:
    """Extend the lease (and record progress); False if this worker no longer owns the run."""
    values: dict[str, Any] = {} if progress_step is None else {"progress_step": progress_step}
    return RUN_LEASE.renew(session, c.run_id, worker, *_attempt(c), **values)


def finish(session: Session, c: Claim, worker: str, performance: float | None, error: str | None = None,
           pruned_at: int | None = None, compute_seconds: float | None = None, precision: str | None = None) -> bool:
    """Mark the run done (or failed with ``error``, or pruned at step ``pruned_at``), with the worker seconds
    it took and the precision it computed in (None: it did not train); False if the lease was lost meanwhile."""
    status = RunStatus.failed if error else RunStatus.pruned if pruned_at is not None else RunStatus.done
    extra: dict[str, Any] = {"progress_step": pruned_at} if pruned_at is not None else {}
    if compute_seconds is not None:
        extra["compute_seconds"] = compute_seconds
    return RUN_LEASE.end(session, c.run_id, worker, *_attempt(c), keep_owner=True, status=status,
                         performance=performance, error=error, finished_at=utcnow(), precision=precision, **extra)


def release(session: Session, c: Claim, worker: str) -> None:
    """Give a run back to the queue unfinished (Ctrl-C): it resumes from its checkpoint (or restarts clean),
    the attempt not counted."""
    RUN_LEASE.end(session, c.run_id, worker, *_attempt(c), status=RunStatus.pending, attempts=Run.attempts - 1,
                  progress_step=0)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a killed worker whose parent died too can stay a zombie (no init reaps it in a container)
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def reap(session: Session, max_attempts: int = MAX_ATTEMPTS, now: datetime | None = None,
         dead: set[str] | frozenset[str] = frozenset()) -> int:
    """Return runs with an expired lease, or a dead worker of this host and PID namespace, to the queue; returns
    how many.
    ``dead``: worker ids known to be dead wherever they ran (an executor saw them die, e.g. a Ray actor)."""
    now = now or utcnow()
    count = 0
    for run in session.scalars(select(Run).where(Run.status == RunStatus.running)).all():
        expires = run.lease_expires
        pid = local_pid(run.worker)  # None unless a process of this host and PID namespace: its death shows here
        dead_local = run.worker in dead or (pid is not None and not _pid_alive(pid))
        if not (dead_local or expires is None or expires < now):
            continue
        reason = "its worker process died" if dead_local else "its lease expired"
        if run.attempts >= max_attempts:
            log.warning("run %d failed: %s, attempt %d of %d", run.id, reason, run.attempts, max_attempts)
            run.status, run.error, run.finished_at = RunStatus.failed, f"gave up after {run.attempts} attempts: {reason}", now
        else:
            log.info("run %d back in the queue: %s (worker %s)", run.id, reason, run.worker)
            run.status, run.worker, run.lease_expires, run.progress_step = RunStatus.pending, None, None, 0
        count += 1
    session.flush()
    return count


def pending_count(session: Session, study_ids: list[int] | None = None) -> int:
    """Pending runs of ``study_ids`` (or of every study)."""
    q = select(func.count()).select_from(Run).where(Run.status == RunStatus.pending)
    if study_ids is not None:
        q = q.where(Run.study_id.in_(study_ids))
    return int(session.scalar(q))
