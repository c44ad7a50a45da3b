"""A tuner stream's lease: whoever holds it is the only one asking and telling that stream's trials.

The study layer's one lease (:data:`wqe.study.lease.STREAM_LEASE`, a conditional UPDATE of ``wqe_tuners``, like
a run's claim): taken only if nobody holds it or its holder's time ran out, extended before each write
(:func:`renew`, which raises LeaseLost if it ran out meanwhile: another process may hold it now), and given
back at the end of an advance. Each call commits at once: an advance is a sequence of short transactions
between Optuna's writes on its own connection (``streams``' docstring says why no transaction of ours may stay
open across them).
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from wqe.store.models import Tuner, utcnow
from wqe.study.errors import LeaseLost
from wqe.study.lease import STREAM_LEASE, owner_id


def lock(s: Session, tuner_id: int) -> bool:
    """Take the lease of unfinished stream ``tuner_id`` if it is free or ran out; whether this process holds it."""
    now = utcnow()
    won = STREAM_LEASE.grant(s, tuner_id, owner_id(unique=True), Tuner.finished.is_(False),
                             (Tuner.lock_owner.is_(None)) | (Tuner.lock_until < now), now=now)
    s.commit()
    return won


def renew(s: Session, tuner_id: int) -> None:
    """Extend the lease before each write; LeaseLost if it ran out meanwhile (another may hold it now)."""
    held = STREAM_LEASE.renew(s, tuner_id, owner_id(unique=True), Tuner.lock_until > utcnow())
    s.commit()
    if not held:
        raise LeaseLost(f"tuner stream {tuner_id}: lease lost mid-advance")


def unlock(s: Session, tuner_id: int) -> None:
    """Give the lease back (if this process still holds it)."""
    STREAM_LEASE.end(s, tuner_id, owner_id(unique=True))
    s.commit()
