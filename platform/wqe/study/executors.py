"""Executors: where a study's workers run (local processes, Ray actors), behind one interface.

Every executor runs the same worker loop (:func:`wqe.study.worker.work`) against the same database queue, so
executors, plain ``platform worker`` processes and ``study run`` can share one study. An executor starts its
workers, replaces the dead while work is left (:func:`wqe.study.remaining.work_left`), calls ``on_tick`` about
every ``tick_s`` seconds (the live progress display), and stops its workers cleanly on Ctrl-C.
"""

from __future__ import annotations

import abc
import os
from typing import Callable


class Executor(abc.ABC):
    """A study's workers somewhere: :meth:`run` until the queue drains, then :meth:`close`."""

    #: How many workers it runs, and at most how many runs each trains in one lockstep pack.
    workers: int
    pack: int
    #: Where the workers run, for the progress display ("" for this machine, " on Ray").
    where: str = ""

    @abc.abstractmethod
    def run(self, on_tick: Callable[[], None] | None = None, tick_s: float = 1.0) -> int:
        """Start the workers and wait until no work is left; KeyboardInterrupt after stopping them if
        interrupted. Returns the runs the workers ended, where the executor knows it (else 0)."""

    def close(self) -> None:
        """Let go of what :meth:`run` started (nothing by default)."""


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def worker_count(asked: int, oversubscribe: bool = False) -> tuple[int, int]:
    """(worker processes to start, cores here): ``asked`` (0: one per core), capped at the cores unless
    ``oversubscribe``. Each worker is a one-thread process; more of them than cores only slows every run down."""
    n = cores()
    if asked == 0:
        return n, n
    return (n, n) if asked > n and not oversubscribe else (asked, n)
