"""The heartbeat: a thread that renews the leases of what a worker holds while it trains.

A pack's runs can spend minutes inside one episode or one update round, so their leases are renewed from a
thread every quarter lease rather than from the training loop. A lease found lost (another worker took the run
over after our lease expired) is recorded, and the writers of that run stop writing. Tuner streams need no
heartbeat: an advance takes well under a second and renews its lease before every write, so a holder that
stalls loses the stream, as it should.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable, Hashable, Mapping

from sqlalchemy.orm import Session

from wqe.study.txn import RETRYABLE

log = logging.getLogger(__name__)


class Heartbeat(threading.Thread):
    """Calls each lease's renewal every ``period_s`` (one transaction a beat) until stopped or all are lost."""

    def __init__(self, session_factory: Callable[[], Session], renewals: Mapping[Hashable, Callable[[Session], bool]],
                 period_s: float, what: str = "lease") -> None:
        super().__init__(daemon=True)
        self.session_factory, self.renewals, self.period_s, self.what = session_factory, dict(renewals), period_s, what
        self.stop = threading.Event()
        self.lost: set[Hashable] = set()

    def beat(self) -> None:
        """Renew every lease not yet lost, in one transaction; record the ones found lost."""
        with self.session_factory() as s:
            for key, renew in self.renewals.items():
                if key not in self.lost and not renew(s):
                    log.warning("%s %s: lease lost (another worker owns it now); stopping its writes", self.what, key)
                    self.lost.add(key)
            s.commit()

    def run(self) -> None:
        """Beat until stopped; a database briefly away is tried again next beat (the lease has slack)."""
        while not self.stop.wait(self.period_s):
            try:
                self.beat()
            except RETRYABLE as err:
                log.warning("heartbeat: database unavailable (%s); trying again next beat", str(err).splitlines()[0])
                continue
            if len(self.lost) == len(self.renewals):
                return
