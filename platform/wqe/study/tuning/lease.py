"""A tuner stream's lease: whoever holds it is the only one asking and telling that stream's trials.

A conditional UPDATE of ``wqe_tuners`` (like a run's claim): the lease is taken only if nobody holds it or
its holder's time ran out, extended before each write (:func:`renew`, which raises LeaseLost if it ran out
meanwhile: another process may hold it now), and given back at the end of an advance. Each call commits.
"""

from __future__ import annotations

import os
import socket
import uuid
from datetime import timedelta

from sqlalchemy import update
from sqlalchemy.orm import Session

from wqe.store.models import Tuner, utcnow
from wqe.study.errors import LeaseLost

#: Seconds a stream's lease lasts: one advance takes well under a second; a holder that died lets go after it.
STREAM_LEASE_S = 60.0
#: Who holds a stream's lease: this process, made unique (two containers can share a hostname and a pid).
OWNER = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def lock(s: Session, tuner_id: int) -> bool:
    """Take the lease of unfinished stream ``tuner_id`` if it is free or ran out; whether this process holds it."""
    now = utcnow()
    res = s.execute(update(Tuner).where(
        Tuner.id == tuner_id, Tuner.finished.is_(False),
        (Tuner.lock_owner.is_(None)) | (Tuner.lock_until < now)).values(
        lock_owner=OWNER, lock_until=now + timedelta(seconds=STREAM_LEASE_S)))
    s.commit()
    return res.rowcount == 1


def renew(s: Session, tuner_id: int) -> None:
    """Extend the lease before each write; LeaseLost if it ran out meanwhile (another may hold it now)."""
    now = utcnow()
    res = s.execute(update(Tuner).where(Tuner.id == tuner_id, Tuner.lock_owner == OWNER, Tuner.lock_until > now)
                    .values(lock_until=now + timedelta(seconds=STREAM_LEASE_S)))
    s.commit()
    if res.rowcount != 1:
        raise LeaseLost(f"tuner stream {tuner_id}: lease lost mid-advance")


def unlock(s: Session, tuner_id: int) -> None:
    """Give the lease back (if this process still holds it)."""
    s.execute(update(Tuner).where(Tuner.id == tuner_id, Tuner.lock_owner == OWNER).values(lock_owner=None,
                                                                                            lock_until=None))
    s.commit()
