"""A run's writer inside a worker: its episodes and test points batched into the store, under its lease."""

from __future__ import annotations

import math
import time
from typing import Any, Callable

from sqlalchemy.orm import Session

from wqe.rl.records import Callback, EpisodeRecord, TestRecord
from wqe.store.models import EpisodeReturn, TestPoint
from wqe.study import queue
from wqe.study.errors import LeaseLost
from wqe.study.heartbeat import Heartbeat
from wqe.study.txn import transaction

#: Seconds between a run's writes while it trains (and at every test point).
FLUSH_SECONDS = 2.0


def finite(values: list[float]) -> list[float | None]:
    """JSON has no NaN (PostgreSQL rejects it): a diverged critic's |TD| is stored as null."""
    return [v if isinstance(v, (int, float)) and math.isfinite(v) else None for v in values]


class StoreWriter(Callback):
    """Trainer callback that batches a run's episodes and test points into the store."""

    def __init__(self, session_factory: Callable[[], Session], claim: queue.Claim, worker: str,
                 beat: Heartbeat | None = None, n_tests: int = 0, step: int = 0) -> None:
        self.session_factory, self.claim, self.worker, self.beat = session_factory, claim, worker, beat
        self.episodes: list[EpisodeReturn] = []
        self.tests: list[TestPoint] = []
        self.n_tests = n_tests  # test points already stored (a resumed run goes on from its checkpoint's)
        self.step = step
        self.last_flush = time.monotonic()

    def on_episode(self, rec: EpisodeRecord) -> None:
        """Buffer a training episode; write the batch when it is a few seconds old."""
        self.episodes.append(EpisodeReturn(run_id=self.claim.run_id, episode=rec.episode, step=rec.step, ret=rec.ret))
        self.step = rec.step
        if time.monotonic() - self.last_flush > FLUSH_SECONDS:
            self.flush()

    def on_test(self, p: TestRecord) -> None:
        """Write a test point (with W, the action choices and the mean |TD| per critic) at once."""
        self.tests.append(TestPoint(run_id=self.claim.run_id, idx=self.n_tests, step=p.step, episode=p.episode,
                                    ret=p.ret, weights=finite(p.weights), choices=list(p.choices),
                                    mean_abs_td=finite(p.mean_abs_td)))
        self.n_tests += 1
        self.flush()

    def _write(self, s: Session) -> None:
        if not queue.renew(s, self.claim, self.worker, self.step):
            raise LeaseLost(f"run {self.claim.run_id}: lease lost")
        s.add_all([*self.episodes, *self.tests])

    def flush(self) -> None:
        """Write what is buffered and renew the lease, in one transaction."""
        if self.beat is not None and self.claim.run_id in self.beat.lost:
            raise LeaseLost(f"run {self.claim.run_id}: lease lost")
        transaction(self.session_factory, self._write, what=f"writing run {self.claim.run_id}")
        # Fresh objects next time: the committed ones stay attached to their closed session.
        self.episodes, self.tests = [], []
        self.last_flush = time.monotonic()


class RunGuard(Callback):
    """One run's writer inside a pack: a lost lease silences this run only; its pack-mates go on. A tuning
    trial also reports to its watch after each test point (``stop_run``: its pruner stopped it, or its member
    diverged: ``stop_error``)."""

    def __init__(self, writer: StoreWriter, watch: Any = None) -> None:
        self.writer, self.watch = writer, watch
        self.lost = False

    @property
    def stop_run(self) -> bool:
        """Whether the run's watch asked to stop it (the trainer checks after each test point)."""
        return self.watch is not None and self.watch.stop_run

    @property
    def stop_error(self) -> str | None:
        """Why the run failed, if its watch stopped it as failed (a diverged member)."""
        return self.watch.stop_error if self.watch is not None else None

    def _call(self, fn: Callable[[], None]) -> None:
        if self.lost:
            return
        try:
            fn()
        except LeaseLost:
            self.lost = True

    def on_episode(self, rec: EpisodeRecord) -> None:
        """Pass the episode to the writer unless the run is lost."""
        self._call(lambda: self.writer.on_episode(rec))

    def on_test(self, p: TestRecord) -> None:
        """Write the test point, then let the trial's watch see it."""
        self._call(lambda: self.writer.on_test(p))
        if self.watch is not None and not self.lost:
            self.watch.on_test(p)

    def flush(self) -> None:
        """Write what is left (unless the lease was lost)."""
        self._call(self.writer.flush)

    def on_checkpoint(self) -> bool:
        """Store everything so far before the run's checkpoint is written; False if the run is not ours."""
        self.flush()
        return not self.lost
