"""The worker loop: claim a pack, train it, record it; between packs, reap dead workers and advance the tuners.

Each worker process is torch-single-threaded (two 1-thread processes each keep their solo speed here, which
beats one 2-thread process). Curves are written in batches (every few seconds and at every test point), each
batch in one transaction that also renews the lease, so the dashboard sees live progress and a worker that
lost its lease cannot write into a run that another worker restarted.
"""

from __future__ import annotations

import logging
import threading
import time

from wqe.envs import allowed_modules, only_modules
from wqe.store.engine import check_schema, make_engine, sessions
from wqe.study import queue, remaining, tuning
from wqe.study.lease import LEASE_SECONDS, owner_id
from wqe.study.txn import transaction, with_retry
from wqe.study.worker.pack import train_claimed
from wqe.study.worker.settings import CheckpointSettings, checkpoint_settings
from wqe.study.worker.signals import interrupts_deferred

log = logging.getLogger(__name__)


class Worker:
    """One worker process's loop over the queue (:func:`work` runs it)."""

    def __init__(self, url: str | None, study_ids: list[int] | None, device: str, pack: int,
                 checkpoints: CheckpointSettings, stop: threading.Event | None) -> None:
        engine = make_engine(url)
        check_schema(engine)
        self.sessions = sessions(engine)
        self.study_ids, self.device, self.pack, self.checkpoints, self.stop = study_ids, device, pack, checkpoints, stop
        self.me = owner_id()
        self.last_reap = 0.0
        self.claims: list[queue.Claim] = []

    def run(self, forever: bool, poll_s: float) -> int:
        """Claim and train packs until the queue is empty (or forever); returns how many runs this worker ended."""
        ended = 0
        try:
            while True:
                self.check_stop()
                self.reap(every=LEASE_SECONDS / 2)
                self.claim()
                if self.claims:
                    ended += self.train()
                    self.advance_tuners()
                elif self.idle(forever, poll_s) == "done":
                    return ended
        except KeyboardInterrupt:
            self.give_back()
            raise

    # ---- the steps ----
    def check_stop(self) -> None:
        """KeyboardInterrupt if this worker was asked to stop (by its executor)."""
        if self.stop is not None and self.stop.is_set():
            raise KeyboardInterrupt

    def reap(self, every: float) -> None:
        """Return runs of dead workers to the queue, at most once per ``every`` seconds."""
        if time.monotonic() - self.last_reap > every:
            transaction(self.sessions, queue.reap, what="reaping expired leases")
            self.last_reap = time.monotonic()

    def claim(self) -> None:
        """Take the next pack. Ctrl-C between a claim's commit and holding it would strand the runs as
        "running" until their lease expired: the claim is one uninterruptible step."""
        with interrupts_deferred():
            self.claims = transaction(self.sessions, queue.claim_pack, self.me, self.study_ids, self.pack,
                                      what="claiming runs")
        if self.claims:
            log.info("%s claimed runs %s (attempts %s)", self.me, [c.run_id for c in self.claims],
                     [c.attempt for c in self.claims])

    def train(self) -> int:
        """Train the claimed pack and record its runs; how many runs it ended."""
        train_claimed(self.sessions, self.claims, self.me, self.device, self.checkpoints, self.stop)
        n, self.claims = len(self.claims), []
        return n

    def advance_tuners(self) -> int:
        """Tell the tuners' ended trials and ask their next ones; how many runs that queued."""
        return with_retry(lambda: tuning.advance(self.sessions, self.study_ids), "advancing the tuners")

    def idle(self, forever: bool, poll_s: float) -> str:
        """Nothing to claim: "again" if runs may be there now, "wait"ed if some are to come, else "done"."""
        # Before calling the queue empty, return runs of dead workers to it (they may be ours to finish); a
        # tuning study queues its next trials as earlier ones end: tell them, ask, and wait for the trials others
        # are training before calling it done.
        if transaction(self.sessions, queue.reap, what="reaping expired leases"):
            self.last_reap = time.monotonic()
            return "again"
        if self.advance_tuners():
            return "again"
        if transaction(self.sessions, queue.pending_count, self.study_ids, what="counting pending runs"):
            return "again"  # another worker's advance queued runs meanwhile
        if transaction(self.sessions, remaining.work_left, self.study_ids, what="checking the tuners"):
            self.wait(min(poll_s, 1.0))
            return "wait"
        if not forever:
            return "done"
        self.wait(poll_s)
        return "wait"

    def wait(self, seconds: float) -> None:
        """Sleep, waking early if asked to stop."""
        if self.stop is not None:
            self.stop.wait(seconds)
        else:
            time.sleep(seconds)

    def give_back(self) -> None:
        """Interrupted: give the runs in hand back to the queue (runs already finished stay finished: a release
        only touches runs still running as ours)."""
        if not self.claims:
            return
        log.info("%s interrupted: giving runs %s back to the queue", self.me, [c.run_id for c in self.claims])
        with interrupts_deferred():
            for c in self.claims:
                transaction(self.sessions, queue.release, c, self.me, what=f"releasing run {c.run_id}")


def work(url: str | None, study_ids: list[int] | None = None, forever: bool = False, device: str = "cpu",
         poll_s: float = 5.0, pack: int = 1, checkpoints: CheckpointSettings | None = None,
         stop: threading.Event | None = None) -> int:
    """Claim and train runs (``pack`` compatible ones at a time, in lockstep) until the queue is empty (or
    forever); returns how many runs this worker ended. Ctrl-C, or ``stop`` set from another thread, gives the
    runs in hand back to the queue after checkpointing them (``checkpoints``: default
    :func:`checkpoint_settings`), and raises KeyboardInterrupt. The worker imports only wqe's own task modules
    and those of ``$WQE_ENV_MODULES``: a run naming another fails without importing it."""
    import torch

    torch.set_num_threads(1)
    with only_modules(allowed_modules()):  # the database names modules; this side says which may load
        return Worker(url, study_ids, device, pack, checkpoints or checkpoint_settings(url), stop).run(forever, poll_s)
