"""A run's performance (paper Section 4): the mean return of its last test episodes. Torch-free, so that the
trainer, the analysis tables and the dashboard share one definition."""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np


class _Test(Protocol):
    step: int
    ret: float


def performance(tests: Sequence[_Test], window: int) -> float:
    """Mean return of the last ``window`` tests after step 0 (the step-0 test only if it is alone)."""
    later = [t.ret for t in tests if t.step > 0] or [t.ret for t in tests]
    return float(np.mean(later[-window:])) if later else float("nan")
