"""Signals while a worker trains: a first Ctrl-C checkpoints and gives the runs back; a claim is never cut off."""

from __future__ import annotations

import logging
import signal
import threading
from contextlib import contextmanager
from typing import Any, Callable, Iterator

log = logging.getLogger(__name__)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def ctrl_c_checkpoints(enabled: bool = True, external: threading.Event | None = None) -> Iterator[Callable[[], bool] | None]:
    """While a pack trains, a first Ctrl-C (SIGINT) asks it to checkpoint at the end of the current step and
    then stop (KeyboardInterrupt), so that the runs given back lose no training; a second Ctrl-C stops at once.
    ``external`` set asks the same (a worker stopped by its executor, e.g. a Ray actor, which gets no signal).
    Yields the trainer's ``stop`` question (None where neither can ask: no checkpoints, or no ``external``
    and signals cannot be caught: not the main thread, or SIGINT ignored); if the pack ends in the step it
    was asked in, the caller records it and then stops."""
    previous = signal.getsignal(signal.SIGINT) if _main_thread() else None
    if previous is None or previous == signal.SIG_IGN or not enabled:
        # (no checkpoints: Ctrl-C stops at once, as it always did)
        yield external.is_set if external is not None else None
        return
    asked = threading.Event()

    def first(signum: int, _frame: Any) -> None:
        asked.set()
        log.info("Ctrl-C: saving checkpoints at the end of this step, then stopping (Ctrl-C again: stop now)")
        signal.signal(signal.SIGINT, signal.default_int_handler)

    signal.signal(signal.SIGINT, first)
    try:
        yield (lambda: asked.is_set() or external.is_set()) if external is not None else asked.is_set
    finally:
        signal.signal(signal.SIGINT, previous)


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) back until the block is done, then raise it: a claim that commits is always
    bound to a name the caller can release, and a release is never cut in half."""
    if not _main_thread():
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
