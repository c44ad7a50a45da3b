"""The local executor: worker processes on this machine, spawned, watched, replaced and stopped."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import sys
import time
from typing import Any, Callable

from wqe.logs import configure_from_env
from wqe.store.engine import make_engine, sessions
from wqe.study import queue, remaining
from wqe.study.executors import Executor
from wqe.study.lease import DEFAULT_STOP_GRACE_SECONDS, LEASE_SECONDS, or_default, stop_grace_seconds
from wqe.study.txn import transaction
from wqe.study.worker import CheckpointSettings, work
from wqe.study.worker.signals import STOP_NOW, stop_signals_as_ctrl_c

#: A worker process stopped by Ctrl-C exits with this code (the shell's 128 + SIGINT).
INTERRUPTED = 130
#: Seconds the pool waits for stopped workers to checkpoint and give their runs back (``WQE_STOP_GRACE_SECONDS``).
STOP_GRACE_S = or_default(stop_grace_seconds, DEFAULT_STOP_GRACE_SECONDS)  # check_settings says why a bad one
#: Seconds it waits for workers stopped at once to give their runs back, before it kills them.
STOP_NOW_GRACE_S = 10.0
log = logging.getLogger(__name__)


def worker_main(url: str, study_ids: list[int] | None, device: str, pack: int = 1,
                checkpoints: CheckpointSettings | None = None, stop: Any = None) -> None:
    """The body of a spawned worker process; exits with :data:`INTERRUPTED` if it was stopped (a stop signal of
    its own, ``stop`` set by the pool, or :data:`STOP_NOW`)."""
    configure_from_env()  # a spawned process starts with no logging set up
    stop_signals_as_ctrl_c(now=True)  # systemd or SLURM may signal every process, not just the parent
    try:
        work(url, study_ids, device=device, pack=pack, checkpoints=checkpoints, stop=stop)
    except KeyboardInterrupt:
        sys.exit(INTERRUPTED)  # its runs went back to the queue; tell the pool it was stopped, not done


class LocalPool(Executor):
    """``workers`` worker processes on this machine (spawned, one torch thread each)."""

    def __init__(self, url: str, study_ids: list[int] | None, workers: int, device: str = "cpu", pack: int = 1,
                 checkpoints: CheckpointSettings | None = None) -> None:
        self.url, self.study_ids, self.workers, self.device, self.pack = url, study_ids, workers, device, pack
        self.checkpoints = checkpoints
        self.sessions = sessions(make_engine(url))
        self.ctx = mp.get_context("spawn")
        # Set to stop every worker gracefully: a SIGTERM sent to this process alone reaches them through it, and
        # a worker that saw the signal itself (Ctrl-C in a terminal reaches the whole group) is not asked twice.
        self.stopping = self.ctx.Event()
        self.procs: list[mp.Process] = []

    def start(self) -> mp.Process:
        """Spawn one more worker process."""
        p = self.ctx.Process(target=worker_main, args=(self.url, self.study_ids, self.device, self.pack,
                                                       self.checkpoints, self.stopping), daemon=False)
        p.start()
        self.procs.append(p)
        return p

    def run(self, on_tick: Callable[[], None] | None = None, tick_s: float = 1.0) -> int:
        """Start the workers and wait for the queue to drain (see :func:`run_pool`)."""
        for _ in range(self.workers):
            self.start()
        last_reap = time.monotonic()
        try:
            while self.procs:
                time.sleep(tick_s)
                if on_tick:
                    on_tick()
                if time.monotonic() - last_reap > LEASE_SECONDS / 2:
                    transaction(self.sessions, queue.reap, what="reaping expired leases")
                    last_reap = time.monotonic()
                if self.watch():
                    log.info("a worker was interrupted: stopping the pool")
                    raise KeyboardInterrupt
        except KeyboardInterrupt:
            self.stop()
            raise
        finally:
            for p in self.procs:  # a third signal, or a worker that never stopped: its runs are reaped later
                if p.is_alive():
                    p.kill()
            if on_tick:
                on_tick()
        return 0

    def watch(self) -> bool:
        """Drop the workers that ended, reap and replace the dead while work is left; True if one was stopped
        by Ctrl-C (on a busy machine the pool must never mistake its interrupted workers for a drained queue)."""
        alive, interrupted = [], False
        for p in list(self.procs):
            if p.is_alive():
                alive.append(p)
            elif p.exitcode == INTERRUPTED:
                interrupted = True
            elif p.exitcode not in (0, None):
                log.warning("worker process %d died (exit code %s); reaping its runs", p.pid, p.exitcode)
                transaction(self.sessions, queue.reap, what="reaping a dead worker's runs")
                if transaction(self.sessions, remaining.work_left, self.study_ids, what="counting pending runs"):
                    alive.append(self.start())
        # Only now (a replacement joined the list as it started): a Ctrl-C or a database error above leaves every
        # worker in the list, to be stopped or terminated.
        self.procs = [p for p in self.procs if p in alive]
        return interrupted

    def stop(self) -> None:
        """Ask every worker to save its runs' checkpoints at the end of its step and give them back (a pack of big
        replay buffers takes seconds), and wait for them; a second stop signal here (or a worker still busy
        after :data:`STOP_GRACE_S`) stops them at once (:data:`STOP_NOW`: they give their runs back as they
        are, to resume from their last periodic checkpoint); one that does not end then is killed and reaped."""
        log.warning("stopping: every worker saves its runs' checkpoints at the end of its step and gives them back "
                    "(a second stop signal: stop at once)")
        self.stopping.set()
        try:
            self.join(STOP_GRACE_S)
        except KeyboardInterrupt:
            log.warning("stopping the workers now: their runs resume from their last periodic checkpoint")
        self.send(STOP_NOW)
        self.join(STOP_NOW_GRACE_S)
        if any(p.is_alive() for p in self.procs):
            log.warning("killing the workers that did not stop; their runs go back to the queue")
            self.send(signal.SIGKILL)
            self.join(STOP_NOW_GRACE_S)
            transaction(self.sessions, queue.reap, what="reaping the killed workers' runs")

    def send(self, sig: int) -> None:
        """Send ``sig`` to every worker process still alive."""
        for p in self.procs:
            if p.is_alive():
                try:
                    os.kill(p.pid, sig)
                except ProcessLookupError:
                    pass  # it ended meanwhile

    def join(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` seconds in all for every worker process to end."""
        deadline = time.monotonic() + timeout_s
        for p in self.procs:
            p.join(timeout=max(0.0, deadline - time.monotonic()))


def run_pool(url: str, study_ids: list[int] | None, workers: int, device: str = "cpu",
             on_tick: Callable[[], None] | None = None, tick_s: float = 1.0, pack: int = 1,
             checkpoints: CheckpointSettings | None = None) -> None:
    """Start ``workers`` local worker processes on the studies and wait for the queue to drain.

    ``on_tick`` is called about every ``tick_s`` seconds (the live progress display). A worker that dies is
    reaped at once (its run goes back to the queue) and replaced while work remains. A worker stopped by
    Ctrl-C stops the pool (KeyboardInterrupt), even if this process did not see the signal itself.
    """
    LocalPool(url, study_ids, workers, device, pack, checkpoints).run(on_tick, tick_s)
