"""Workers: claim a run, train it, write its curves as it goes, record done or failed; and the local pool.

Each worker process is torch-single-threaded (two 1-thread processes each keep their solo speed here, which
beats one 2-thread process). Curves are written in batches (every few seconds and at every test point), each
batch in one transaction that also renews the lease, so the dashboard sees live progress and a worker that
lost its lease cannot write into a run that another worker restarted.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from contextlib import contextmanager
from typing import Any, Callable, Iterator, TypeVar

from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.exc import DBAPIError, OperationalError

from wqe.envs import EnvError
from wqe.rl.config import ConfigError, MemberConfig, TrainConfig, describe_validation_error
from wqe.store.engine import check_schema, make_engine, sessions
from wqe.store.models import EpisodeReturn, Member, Run, TestPoint
from wqe.study import queue

FLUSH_SECONDS = 2.0
#: A worker process stopped by Ctrl-C exits with this code (the shell's 128 + SIGINT).
INTERRUPTED = 130
#: Retrying the database: the first wait, its growth factor, its ceiling, and the total patience.
RETRY_FIRST_S, RETRY_FACTOR, RETRY_MAX_S, RETRY_BUDGET_S = 0.2, 2.0, 5.0, 120.0
T = TypeVar("T")
log = logging.getLogger(__name__)


class LeaseLost(RuntimeError):
    """Another worker owns this run now (our lease expired); stop without writing."""


def _finite(values: list[float]) -> list[float | None]:
    # JSON has no NaN (PostgreSQL rejects it): a diverged critic's |TD| is stored as null.
    return [v if isinstance(v, (int, float)) and math.isfinite(v) else None for v in values]


def with_retry(fn: Callable[[], T], what: str, budget_s: float = RETRY_BUDGET_S) -> T:
    """Call ``fn``, retrying with exponential backoff while the database is unavailable or locked."""
    delay, waited = RETRY_FIRST_S, 0.0
    while True:
        try:
            return fn()
        except (OperationalError, DBAPIError) as err:
            first = str(err).splitlines()[0]
            if waited >= budget_s:
                log.error("%s: giving up after %.0f s: %s", what, waited, first)
                raise RuntimeError(f"{what}: database unavailable for {waited:.0f} s: {first}") from None
            log.warning("%s: database unavailable (%s); retrying in %.1f s", what, first, delay)
            time.sleep(delay)
            waited += delay
            delay = min(delay * RETRY_FACTOR, RETRY_MAX_S)


class StoreWriter:
    """Trainer callback that batches a run's episodes and test points into the store."""

    def __init__(self, session_factory, claim: queue.Claim, worker: str, beat: "Heartbeat | None" = None) -> None:
        self.session_factory, self.claim, self.worker, self.beat = session_factory, claim, worker, beat
        self.episodes: list[EpisodeReturn] = []
        self.tests: list[TestPoint] = []
        self.n_tests = 0
        self.step = 0
        self.last_flush = time.monotonic()

    def on_episode(self, rec: Any) -> None:
        self.episodes.append(EpisodeReturn(run_id=self.claim.run_id, episode=rec.episode, step=rec.step, ret=rec.ret))
        self.step = rec.step
        if time.monotonic() - self.last_flush > FLUSH_SECONDS:
            self.flush()

    def on_test(self, p: Any) -> None:
        self.tests.append(TestPoint(run_id=self.claim.run_id, idx=self.n_tests, step=p.step, episode=p.episode,
                                    ret=p.ret, weights=_finite(p.weights), choices=list(p.choices),
                                    mean_abs_td=_finite(p.mean_abs_td)))
        self.n_tests += 1
        self.flush()

    def flush(self) -> None:
        """Write what is buffered and renew the lease, in one transaction."""
        if self.beat is not None and self.claim.run_id in self.beat.lost_runs:
            raise LeaseLost(f"run {self.claim.run_id}: lease lost")

        def write() -> None:
            with self.session_factory() as s:
                if not queue.renew(s, self.claim, self.worker, self.step):
                    s.rollback()
                    raise LeaseLost(f"run {self.claim.run_id}: lease lost")
                s.add_all([*self.episodes, *self.tests])
                s.commit()
        with_retry(write, f"writing run {self.claim.run_id}")
        # Fresh objects next time: the committed ones stay attached to their closed session.
        self.episodes, self.tests = [], []
        self.last_flush = time.monotonic()


class Heartbeat(threading.Thread):
    """Renews the leases of a pack's claims every quarter lease while it trains, even inside a long episode."""

    def __init__(self, session_factory, claims: list[queue.Claim], worker: str) -> None:
        super().__init__(daemon=True)
        self.session_factory, self.claims, self.worker = session_factory, claims, worker
        self.stop = threading.Event()
        self.lost_runs: set[int] = set()

    def run(self) -> None:
        while not self.stop.wait(queue.LEASE_SECONDS / 4):
            try:
                with self.session_factory() as s:
                    for c in self.claims:
                        if c.run_id not in self.lost_runs and not queue.renew(s, c, self.worker):
                            log.warning("run %d: lease lost (another worker owns it now); stopping its writes",
                                        c.run_id)
                            self.lost_runs.add(c.run_id)
                    s.commit()
                if len(self.lost_runs) == len(self.claims):
                    return
            except (OperationalError, DBAPIError) as err:
                log.warning("heartbeat: database unavailable (%s); trying again next beat",
                            str(err).splitlines()[0])
                continue  # the database is briefly away: try again next beat; the lease has slack


class _RunGuard:
    """One run's writer inside a pack: a lost lease silences this run only; its pack-mates go on."""

    def __init__(self, writer: StoreWriter) -> None:
        self.writer = writer
        self.lost = False

    def _call(self, fn: Callable[[], None]) -> None:
        if self.lost:
            return
        try:
            fn()
        except LeaseLost:
            self.lost = True

    def on_episode(self, rec: Any) -> None:
        self._call(lambda: self.writer.on_episode(rec))

    def on_test(self, p: Any) -> None:
        self._call(lambda: self.writer.on_test(p))

    def flush(self) -> None:
        """Write what is left (unless the lease was lost)."""
        self._call(self.writer.flush)


def train_claimed(session_factory, claims: queue.Claim | list[queue.Claim], worker: str, device: str = "cpu") -> None:
    """Train claimed runs as one lockstep pack and record each done or failed (with its error)."""
    claims = [claims] if isinstance(claims, queue.Claim) else list(claims)
    beat = Heartbeat(session_factory, claims, worker)
    beat.start()
    try:
        _train_claimed(session_factory, claims, worker, device, beat)
    finally:
        beat.stop.set()


def _train_claimed(session_factory, claims: list[queue.Claim], worker: str, device: str, beat: Heartbeat) -> None:
    from wqe.rl.trainer import train_runs

    guards = [_RunGuard(StoreWriter(session_factory, c, worker, beat)) for c in claims]
    try:
        cfgs, members = _load_pack(session_factory, claims)
        results = train_runs(cfgs, members, device=device, callbacks=guards)
        for g in guards:
            g.flush()
    except Exception as err:  # noqa: BLE001 - a pack that raises is recorded as failed, the queue goes on
        msg = _failure_line(err)
        log.error("runs %s failed: %s", [c.run_id for c in claims], msg)
        for c, g in zip(claims, guards):
            if not g.lost:
                with_retry(lambda c=c: _finish(session_factory, c, worker, None, msg), "recording a failure")
        return
    for c, g, res in zip(claims, guards, results):
        if g.lost:
            continue
        if res.error is not None:  # its task failed mid-run; its pack-mates trained on
            log.error("run %d failed: %s", c.run_id, res.error)
            with_retry(lambda c=c, e=res.error: _finish(session_factory, c, worker, None, e), "recording a failure")
            continue
        perf = res.performance if math.isfinite(res.performance) else None
        log.info("run %d done: performance %s", c.run_id, perf)
        with_retry(lambda c=c, perf=perf: _finish(session_factory, c, worker, perf, None), f"finishing run {c.run_id}")


def _load_pack(session_factory, claims: list[queue.Claim]) -> tuple[list[TrainConfig], list[list[MemberConfig]]]:  # noqa: ANN001
    """The claimed runs' configs and members (each ensemble's members load once; a pack may hold several)."""
    cfgs, members, by_ensemble = [], [], {}
    with session_factory() as s:
        for c in claims:
            run = s.get(Run, c.run_id)
            if run.ensemble_id not in by_ensemble:
                by_ensemble[run.ensemble_id] = [MemberConfig(**m.config) for m in s.scalars(
                    select(Member).where(Member.ensemble_id == run.ensemble_id).order_by(Member.position))]
            members.append(by_ensemble[run.ensemble_id])
            try:
                cfgs.append(TrainConfig(**run.config))
            except ValidationError as err:  # e.g. a task this worker cannot import
                raise ConfigError(describe_validation_error(err, "run config")) from None
    return cfgs, members


def _failure_line(err: Exception) -> str:
    """What a failed run records: the error's one line; where it came from, unless it is a task or config error
    (those say what is wrong themselves)."""
    text = str(err).splitlines()[0] if str(err) else ""
    if isinstance(err, (EnvError, ConfigError)):
        return text
    last = traceback.extract_tb(err.__traceback__)[-1]
    return f"{type(err).__name__}: {text} (at {last.filename.rsplit('/', 1)[-1]}:{last.lineno})"


def _finish(session_factory, claim, worker, perf, error) -> None:  # noqa: ANN001, N803
    with session_factory() as s:
        queue.finish(s, claim, worker, perf, error)


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) back until the block is done, then raise it: a claim that commits is always
    bound to a name the caller can release, and a release is never cut in half."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread receives signals
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            raise KeyboardInterrupt


def work(url: str | None, study_ids: list[int] | None = None, forever: bool = False, device: str = "cpu",
         poll_s: float = 5.0, pack: int = 1) -> int:
    """Claim and train runs (``pack`` compatible ones at a time, in lockstep) until the queue is empty (or
    forever); returns how many runs this worker ended. Ctrl-C gives the runs in hand back to the queue."""
    import torch

    torch.set_num_threads(1)
    engine = make_engine(url)
    check_schema(engine)
    session_factory = sessions(engine)
    me = queue.worker_id()
    n = 0
    last_reap = 0.0
    claims: list[queue.Claim] = []
    try:
        while True:
            if time.monotonic() - last_reap > queue.LEASE_SECONDS / 2:
                with_retry(lambda: _in_session(session_factory, queue.reap), "reaping expired leases")
                last_reap = time.monotonic()
            # Ctrl-C between a claim's commit and this assignment would strand the runs as "running" until
            # their lease expired: the claim is one uninterruptible step.
            with interrupts_deferred():
                claims = with_retry(lambda: _in_session(session_factory, queue.claim_pack, me, study_ids, pack),
                                    "claiming runs")
            if claims:
                log.info("%s claimed runs %s (attempts %s)", me, [c.run_id for c in claims],
                         [c.attempt for c in claims])
            if not claims:
                # Before calling the queue empty, return runs of dead workers to it (they may be ours to finish).
                if with_retry(lambda: _in_session(session_factory, queue.reap), "reaping expired leases"):
                    last_reap = time.monotonic()
                    continue
                if not forever:
                    return n
                time.sleep(poll_s)
                continue
            train_claimed(session_factory, claims, me, device)
            n += len(claims)
            claims = []
    except KeyboardInterrupt:
        if claims:  # runs already finished stay finished: release only touches runs still running as ours
            log.info("%s interrupted: giving runs %s back to the queue", me, [c.run_id for c in claims])
            with interrupts_deferred():
                for c in claims:
                    with_retry(lambda c=c: _release(session_factory, c, me), f"releasing run {c.run_id}")
        raise


def _release(session_factory, claim: queue.Claim, worker: str) -> None:
    _in_session(session_factory, queue.release, claim, worker)


def _in_session(session_factory, fn: Callable[..., T], *args: Any) -> T:
    """``fn(session, *args)`` in a fresh session: with_retry must never reuse a session whose transaction failed."""
    with session_factory() as s:
        return fn(s, *args)


def _worker_main(url: str, study_ids: list[int] | None, device: str, pack: int = 1) -> None:
    level = os.environ.get("WQE_LOG_LEVEL")
    if level:  # a spawned process starts with no logging set up: use the parent's level and format
        from wqe.cli import configure_logging

        configure_logging(level)
    try:
        work(url, study_ids, device=device, pack=pack)
    except KeyboardInterrupt:
        sys.exit(INTERRUPTED)  # its runs went back to the queue; tell the pool it was stopped, not done


def run_pool(url: str, study_ids: list[int] | None, workers: int, device: str = "cpu",
             on_tick: Callable[[], None] | None = None, tick_s: float = 1.0, pack: int = 1) -> None:
    """Start ``workers`` local worker processes on the studies and wait for the queue to drain.

    ``on_tick`` is called about every ``tick_s`` seconds (the live progress display). A worker that dies is
    reaped at once (its run goes back to the queue) and replaced while work remains. A worker stopped by
    Ctrl-C stops the pool (KeyboardInterrupt), even if this process did not see the signal itself: on a busy
    machine the pool must never mistake its interrupted workers for a drained queue.
    """
    ctx = mp.get_context("spawn")
    engine = make_engine(url)
    session_factory = sessions(engine)

    def start() -> mp.Process:
        p = ctx.Process(target=_worker_main, args=(url, study_ids, device, pack), daemon=False)
        p.start()
        return p

    procs = [start() for _ in range(workers)]
    last_reap = time.monotonic()
    try:
        while procs:
            time.sleep(tick_s)
            if on_tick:
                on_tick()
            if time.monotonic() - last_reap > queue.LEASE_SECONDS / 2:
                with_retry(lambda: _in_session(session_factory, queue.reap), "reaping expired leases")
                last_reap = time.monotonic()
            alive, interrupted = [], False
            for p in procs:
                if p.is_alive():
                    alive.append(p)
                elif p.exitcode == INTERRUPTED:
                    interrupted = True
                elif p.exitcode not in (0, None):
                    log.warning("worker process %d died (exit code %s); reaping its runs", p.pid, p.exitcode)
                    with_retry(lambda: _in_session(session_factory, queue.reap), "reaping a dead worker's runs")
                    pending = with_retry(lambda: _in_session(session_factory, queue.pending_count, study_ids),
                                         "counting pending runs")
                    if pending:
                        alive.append(start())
            procs = alive
            if interrupted:
                log.info("a worker was interrupted: stopping the pool")
                raise KeyboardInterrupt
    except KeyboardInterrupt:
        deadline = time.monotonic() + 5
        for p in procs:  # the workers saw the same Ctrl-C and are giving their runs back
            p.join(timeout=max(0.0, deadline - time.monotonic()))
        for p in procs:  # one that did not (it was not in the terminal's process group): ask it to
            if p.is_alive():
                os.kill(p.pid, signal.SIGINT)
        for p in procs:
            p.join(timeout=30)
        raise
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        if on_tick:
            on_tick()
