"""A run's performance (paper Section 4): the mean return of its last test episodes. Torch-free, so that the
trainer, the analysis tables and the dashboard share one definition."""

from __future__ import annotations

from typing import Protocol, Sequence, TypeVar

import numpy as np


class _Test(Protocol):
    step: int
    ret: float


T = TypeVar("T", bound=_Test)


def performance_window(tests: Sequence[T], window: int) -> list[T]:
    """The tests a run's performance averages: the last ``window`` after step 0 (the step-0 test only if it is
    alone)."""
    later = [t for t in tests if t.step > 0] or list(tests)
    return later[-window:]


def performance(tests: Sequence[_Test], window: int) -> float:
    """Mean return of the tests in :func:`performance_window`."""
    rets = [t.ret for t in performance_window(tests, window)]
    return float(np.mean(rets)) if rets else float("nan")
