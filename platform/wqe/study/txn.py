"""The one transaction idiom of the study layer: a function run in a fresh session, retried while the database
is away, committed on success and rolled back on error.

Queue and lease functions take a session and never commit; whoever calls them through :func:`transaction`
owns the transaction (Optuna's ``_create_scoped_session`` is the model). A fresh session per try matters: a
session whose transaction failed must never be reused, so a retry starts from nothing.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Callable, TypeVar

from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session

from wqe.store.engine import mask_urls

#: Retrying the database: the first wait, its growth factor, its ceiling, and the total patience.
RETRY_FIRST_S, RETRY_FACTOR, RETRY_MAX_S, RETRY_BUDGET_S = 0.2, 2.0, 5.0, 120.0
#: What counts as "the database is away or locked for now": worth a retry.
RETRYABLE = (OperationalError, DBAPIError)
T = TypeVar("T")
log = logging.getLogger(__name__)


def with_retry(fn: Callable[[], T], what: str, budget_s: float = RETRY_BUDGET_S) -> T:
    """Call ``fn``, retrying with exponential backoff while the database is unavailable or locked."""
    delay, waited = RETRY_FIRST_S, 0.0
    while True:
        try:
            return fn()
        except RETRYABLE as err:
            first = mask_urls(str(err).splitlines()[0])  # (a driver's message may quote its DSN)
            if waited >= budget_s:
                log.error("%s: giving up after %.0f s: %s", what, waited, first)
                raise RuntimeError(f"{what}: database unavailable for {waited:.0f} s: {first}") from None
            log.warning("%s: database unavailable (%s); retrying in %.1f s", what, first, delay)
            time.sleep(delay)
            waited += delay
            delay = min(delay * RETRY_FACTOR, RETRY_MAX_S)


def in_session(session_factory: Callable[[], Session], fn: Callable[..., T], *args: Any) -> T:
    """``fn(session, *args)`` in a fresh session, committed if it returns, rolled back if it raises."""
    with session_factory() as s:
        try:
            out = fn(s, *args)
            s.commit()
            return out
        except BaseException:
            s.rollback()
            raise


def transaction(session_factory: Callable[[], Session], fn: Callable[..., T], *args: Any, what: str) -> T:
    """``fn(session, *args)`` as one transaction (:func:`in_session`), retried (:func:`with_retry`) as ``what``."""
    return with_retry(lambda: in_session(session_factory, fn, *args), what)
