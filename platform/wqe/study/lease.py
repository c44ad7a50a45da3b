"""Leases: the one way a process holds a row of the store (a run it trains, a tuner stream it advances).

A lease is a conditional UPDATE that exactly one process can win, on any database: the row gets the owner's id
and an expiry time; the owner renews it while it works; whoever finds it expired may take the row over (the
reaper for runs, the next advance for streams). Every write a holder makes is conditional on still holding
it, so a holder whose lease ran out stops without writing. These functions never commit: the caller's
transaction (:func:`wqe.study.txn.transaction`) does.
"""

from __future__ import annotations

import functools
import os
import socket
import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta
from collections.abc import Callable, Mapping
from typing import Any

from sqlalchemy import ColumnElement, update
from sqlalchemy.orm import InstrumentedAttribute, Session

from wqe.rl.config import ConfigError
from wqe.store.models import Run, Tuner, utcnow

#: The shortest run lease ``WQE_LEASE_SECONDS`` may ask for: a shorter one runs out over a slow heartbeat (a busy
#: database, a checkpoint being written), and a run whose lease ran out is trained twice.
MIN_LEASE_SECONDS = 10.0
DEFAULT_LEASE_SECONDS = 120.0


def env_number(name: str, default: float, minimum: float, integer: bool = False,
               environ: Mapping[str, str] | None = None) -> float:
    """The number in environment variable ``name`` (``default`` if unset), at least ``minimum``; a ConfigError
    (one line, naming the variable) otherwise."""
    raw = (os.environ if environ is None else environ).get(name, "").strip()
    if not raw:
        return default
    kind = "a whole number" if integer else "a finite number"
    try:
        value = int(raw) if integer else float(raw)
    except ValueError:
        value = None
    if value is None or not minimum <= value < float("inf"):  # (NaN fails the comparison too)
        raise ConfigError(f"bad {name}={raw!r}: give {kind} of at least {minimum:g}")
    return value


def lease_seconds(environ: Mapping[str, str] | None = None) -> float:
    """``WQE_LEASE_SECONDS`` (default 120, at least :data:`MIN_LEASE_SECONDS`), or a ConfigError."""
    return env_number("WQE_LEASE_SECONDS", DEFAULT_LEASE_SECONDS, MIN_LEASE_SECONDS, environ=environ)


#: Seconds a stopped pool waits for its workers to checkpoint and give their runs back, unless told otherwise.
DEFAULT_STOP_GRACE_SECONDS = 30.0


def stop_grace_seconds(environ: Mapping[str, str] | None = None) -> float:
    """``WQE_STOP_GRACE_SECONDS`` (default 30, at least 0), or a ConfigError."""
    return env_number("WQE_STOP_GRACE_SECONDS", DEFAULT_STOP_GRACE_SECONDS, 0.0, environ=environ)


def or_default(read: Callable[[], float], default: float) -> float:
    """``read()``, or ``default`` if the variable it reads is bad: importing never fails on one (the command line
    checks them first, one line naming it)."""
    try:
        return read()
    except ConfigError:
        return default


#: Seconds a run's claim stays valid without renewal (``WQE_LEASE_SECONDS``; its heartbeat renews every quarter).
LEASE_SECONDS = or_default(lease_seconds, DEFAULT_LEASE_SECONDS)
#: Seconds a tuner stream's lease lasts: one advance takes well under a second; a holder that died lets go after it.
STREAM_LEASE_S = 60.0


_TOKENS: dict[int, str] = {}
#: Stands for a part of :func:`host_tag` this system does not expose (no ``/proc``, e.g. macOS).
UNKNOWN = "-"


@functools.lru_cache(maxsize=1)
def host_tag() -> str:
    """What tells this machine and PID namespace apart from others of the same hostname: the first 8 characters
    of the boot id and the PID namespace's inode, ``bootid8.inode`` (``-`` for a part without ``/proc``)."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as fh:
            boot = fh.read().strip().replace("-", "")[:8] or UNKNOWN
    except OSError:
        boot = UNKNOWN
    try:
        ns = str(os.stat("/proc/self/ns/pid").st_ino)
    except OSError:
        ns = UNKNOWN
    return f"{boot}.{ns}"


def local_owner(pid: int) -> str:
    """The owner id process ``pid`` of this host and PID namespace has: ``host:bootid8.inode:pid``."""
    return f"{socket.gethostname()}:{host_tag()}:{pid}"


def local_pid(owner: str | None) -> int | None:
    """The pid of ``owner`` if it is a process of this host, boot and PID namespace (so that its death can be
    seen here), else None: another container of the same hostname, another host, or an id of the old ``host:pid``
    form, whose runs wait for their lease to expire."""
    parts = (owner or "").rsplit(":", 2)
    if len(parts) != 3 or not parts[2].isdigit() or parts[:2] != [socket.gethostname(), host_tag()]:
        return None
    return int(parts[2])


def owner_id(unique: bool = False) -> str:
    """This process's identity as a lease holder: ``host:bootid8.inode:pid`` (:func:`local_owner`; the reaper
    tells a dead worker of this host and PID namespace by it); with ``unique``, ``...:pid:token``, a token drawn
    once per process, for leases no reaper reads (tuner streams): two containers can share a hostname and a pid,
    and must never renew each other's lease."""
    base = local_owner(os.getpid())
    if not unique:
        return base
    token = _TOKENS.setdefault(os.getpid(), uuid.uuid4().hex[:8])  # a forked child draws its own
    return f"{base}:{token}"


@dataclass(frozen=True)
class Lease:
    """Which columns of which table hold a lease (its owner and its expiry), and how long one lasts."""

    table: Any
    owner: InstrumentedAttribute
    expires: InstrumentedAttribute
    seconds: float

    def _update(self, row_id: int, *where: ColumnElement[bool]):  # noqa: ANN202
        return update(self.table).where(self.table.id == row_id, *where)

    def grant(self, session: Session, row_id: int, owner: str, *where: ColumnElement[bool],
              now: datetime | None = None, **values: Any) -> bool:
        """Give the row to ``owner`` if ``where`` holds (e.g. it is pending, or its lease is free); True if won."""
        now = now or utcnow()
        values = {self.owner.key: owner, self.expires.key: now + timedelta(seconds=self.seconds), **values}
        res = session.execute(self._update(row_id, *where).values(**values))
        return res.rowcount == 1

    def renew(self, session: Session, row_id: int, owner: str, *where: ColumnElement[bool], **values: Any) -> bool:
        """Extend ``owner``'s lease (and write ``values``) if it still holds the row; False if it does not."""
        values = {self.expires.key: utcnow() + timedelta(seconds=self.seconds), **values}
        res = session.execute(self._update(row_id, self.owner == owner, *where).values(**values))
        return res.rowcount == 1

    def end(self, session: Session, row_id: int, owner: str, *where: ColumnElement[bool], keep_owner: bool = False,
            **values: Any) -> bool:
        """End ``owner``'s lease (writing ``values``; the owner stays recorded with ``keep_owner``); False if it
        did not hold the row."""
        cleared = {self.expires.key: None} if keep_owner else {self.owner.key: None, self.expires.key: None}
        res = session.execute(self._update(row_id, self.owner == owner, *where).values(**cleared, **values))
        return res.rowcount == 1


#: A run's lease: ``runs.worker`` until ``runs.lease_expires`` (granted by a claim).
RUN_LEASE = Lease(Run, Run.worker, Run.lease_expires, LEASE_SECONDS)
#: A tuner stream's lease: ``wqe_tuners.lock_owner`` until ``lock_until`` (taken by whoever advances it).
STREAM_LEASE = Lease(Tuner, Tuner.lock_owner, Tuner.lock_until, STREAM_LEASE_S)
