"""Signals while a worker trains: a first stop signal (Ctrl-C, SIGTERM, SIGHUP) checkpoints and gives the runs
back; a second stops at once; a claim is never cut off.

SIGTERM is what ``docker stop``, systemd and a SLURM time limit send, SIGHUP what a closed terminal sends: a
process that called :func:`stop_signals_as_ctrl_c` treats both exactly as Ctrl-C. A pool forwards a stop to
its worker processes (which see no SIGTERM sent to the parent alone) through an event, which is idempotent
(a worker that saw the signal itself too is not stopped twice), and :data:`STOP_NOW` to stop them at once.
"""

from __future__ import annotations

import logging
import signal
import threading
from contextlib import contextmanager
from typing import Any, Callable, Iterator

log = logging.getLogger(__name__)

#: The signals that stop a worker as Ctrl-C does: the first one gracefully, the next one at once.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: What a pool sends its worker processes to stop them at once (its own second stop signal).
STOP_NOW = signal.SIGUSR1


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _caught(signals: tuple[signal.Signals, ...]) -> dict[signal.Signals, Any]:
    # The signals of ``signals`` that this process turns into KeyboardInterrupt (a Python handler is set), with
    # their handlers; none outside the main thread (only it receives signals).
    if not _main_thread():
        return {}
    handlers = {s: signal.getsignal(s) for s in signals}
    return {s: h for s, h in handlers.items() if callable(h)}


def stop_signals_as_ctrl_c(now: bool = False) -> None:
    """Make SIGTERM and SIGHUP stop this process as Ctrl-C does (KeyboardInterrupt, and a graceful stop where a
    pack trains); a signal this process was started ignoring (SIGHUP under nohup) stays ignored. With ``now``
    (a pool's worker process), :data:`STOP_NOW` stops it at once. Main thread only."""
    if not _main_thread():
        return
    for sig in (signal.SIGTERM, signal.SIGHUP) + ((STOP_NOW,) if now else ()):
        if signal.getsignal(sig) != signal.SIG_IGN:
            signal.signal(sig, signal.default_int_handler)


@contextmanager
def ctrl_c_checkpoints(enabled: bool = True, external: Any = None) -> Iterator[Callable[[], bool] | None]:
    """While a pack trains, a first stop signal (:data:`STOP_SIGNALS`: Ctrl-C, and SIGTERM/SIGHUP where
    :func:`stop_signals_as_ctrl_c` was called) asks it to checkpoint at the end of the current step and then
    stop (KeyboardInterrupt), so that the runs given back lose no training; a second stops at once.
    ``external`` (an event: ``is_set()``) set asks the same (a worker stopped by its executor: a Ray actor, a
    pool's process whose parent got the signal alone). Yields the trainer's ``stop`` question (None where
    neither can ask: no checkpoints, or no ``external`` and no stop signal is caught); if the pack ends in
    the step it was asked in, the caller records it and then stops."""
    previous = _caught(STOP_SIGNALS)
    if not previous or not enabled:
        # (no checkpoints: a stop signal stops at once, as it always did)
        yield external.is_set if external is not None else None
        return
    asked = threading.Event()

    def first(signum: int, _frame: Any) -> None:
        asked.set()
        log.info("%s: saving checkpoints at the end of this step, then stopping (again: stop now)",
                 signal.Signals(signum).name)
        for sig in previous:
            signal.signal(sig, signal.default_int_handler)

    for sig in previous:
        signal.signal(sig, first)
    try:
        yield (lambda: asked.is_set() or external.is_set()) if external is not None else asked.is_set
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold stop signals (Ctrl-C, and SIGTERM, SIGHUP and :data:`STOP_NOW` where they stop this process) back
    until the block is done, then raise KeyboardInterrupt: a claim that commits is always bound to a name the
    caller can release, and a release is never cut in half."""
    previous = _caught(STOP_SIGNALS + (STOP_NOW,))
    if not previous:
        yield  # nothing to hold back (or not the main thread: only it receives signals)
        return
    caught: list[int] = []
    for sig in previous:
        signal.signal(sig, lambda signum, _frame: caught.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if caught:
            raise KeyboardInterrupt
