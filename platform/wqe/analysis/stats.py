"""The paper's statistics and the robust aggregates the field now expects: pure functions over arrays.

- :func:`mean_ci`: mean and a Student-t 95% confidence interval over runs (the paper's CI over 30 or 10 runs;
  with few runs the t quantile is honest where 1.96 is not).
- :func:`cell_regret`: Eq. 11's relative regret within each (env, group) cell; :func:`relative_regret`
  sums it over envs and groups (Table 2).
- :func:`paired_difference`: mean and CI of per-ensemble differences between two aggregations.
- :func:`iqm`, :func:`stratified_bootstrap_ci`, :func:`probability_of_improvement`: rliable's aggregates
  (Agarwal et al., 2021).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy import stats as sps


@dataclass(frozen=True)
class Estimate:
    """A point estimate with a confidence interval and the sample size."""

    n: int
    mean: float
    ci_low: float
    ci_high: float


def mean_ci(x: Sequence[float], level: float = 0.95) -> Estimate:
    """Mean with a two-sided Student-t interval over finite values; with one value the bounds are NaN."""
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    n = a.size
    if n == 0:
        return Estimate(0, float("nan"), float("nan"), float("nan"))
    m = float(a.mean())
    if n == 1:
        return Estimate(1, m, float("nan"), float("nan"))
    half = float(sps.t.ppf(0.5 + level / 2, n - 1) * a.std(ddof=1) / np.sqrt(n))
    return Estimate(n, m, m - half, m + half)


CellKey = tuple[str, str]  # (env, group)


def cell_regret(perf: Mapping[CellKey, Mapping[str, float]],
                aggregations: Sequence[str] | None = None) -> dict[CellKey, dict[str, float]]:
    """Eq. 11 within each cell: ``|(max_l p_egl - p_egk) / (max_l p_egl - min_l p_egl)|`` per aggregation k.

    ``perf[(env, group)][aggregation]`` is the cell's mean performance; ``aggregations`` defaults to every
    aggregation seen in any cell. A cell where every aggregation ties (max = min) is 0 for all: nobody is worse
    than the best there. A cell missing an aggregation (or holding NaN) is NaN for all, since its max and min
    are not known yet.
    """
    aggs = list(aggregations) if aggregations is not None else sorted({k for cell in perf.values() for k in cell})
    out: dict[CellKey, dict[str, float]] = {}
    for key, cell in perf.items():
        vals = {k: float(cell.get(k, float("nan"))) for k in aggs}
        if not vals or any(not np.isfinite(v) for v in vals.values()):
            out[key] = {k: float("nan") for k in aggs}
            continue
        hi, lo = max(vals.values()), min(vals.values())
        out[key] = {k: (0.0 if hi == lo else abs((hi - v) / (hi - lo))) for k, v in vals.items()}
    return out


def relative_regret(perf: Mapping[CellKey, Mapping[str, float]],
                    aggregations: Sequence[str] | None = None) -> dict[str, float]:
    """Eq. 11: ``R(k) = sum_{e,g} |(max_l p_egl - p_egk) / (max_l p_egl - min_l p_egl)|``: cell_regret summed.

    Cells that :func:`cell_regret` leaves NaN (an aggregation missing) are skipped for every aggregation, so
    the sums stay comparable; with no complete cell at all the regret is NaN (unknown), not 0.
    """
    per_cell = [c for c in cell_regret(perf, aggregations).values() if all(np.isfinite(v) for v in c.values())]
    aggs = list(aggregations) if aggregations is not None else sorted({k for cell in perf.values() for k in cell})
    if not per_cell:
        return {k: float("nan") for k in aggs}
    return {k: float(sum(c[k] for c in per_cell)) for k in aggs}


def paired_difference(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> Estimate:
    """Mean and t-interval of ``a_i - b_i`` over pairs (the same ensemble under two aggregations)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired samples differ in length: {x.shape} vs {y.shape}")
    return mean_ci(x - y, level)


def iqm(x: Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy's 25% trimmed mean)."""
    a = np.asarray(x, dtype=float)
    return float(sps.trim_mean(a, 0.25)) if a.size else float("nan")


def stratified_bootstrap_ci(strata: Sequence[Sequence[float]], statistic: Callable[[np.ndarray], float] = iqm,
                            reps: int = 2000, level: float = 0.95, seed: int = 0) -> Estimate:
    """Percentile bootstrap CI of ``statistic`` over all runs, resampling runs within each stratum (task)."""
    rng = np.random.default_rng(seed)
    arrays = [np.asarray(s, dtype=float) for s in strata if len(s)]
    if not arrays:
        return Estimate(0, float("nan"), float("nan"), float("nan"))
    point = statistic(np.concatenate(arrays))
    boots = np.empty(reps)
    for i in range(reps):
        boots[i] = statistic(np.concatenate([a[rng.integers(0, a.size, a.size)] for a in arrays]))
    lo, hi = np.quantile(boots, [(1 - level) / 2, (1 + level) / 2])
    return Estimate(sum(a.size for a in arrays), float(point), float(lo), float(hi))


def probability_of_improvement(x: Sequence[Sequence[float]], y: Sequence[Sequence[float]]) -> float:
    """P(X > Y) averaged over tasks: per task the Mann-Whitney probability that a run of X beats one of Y."""
    per_task = []
    for xs, ys in zip(x, y):
        a, b = np.asarray(xs, dtype=float)[:, None], np.asarray(ys, dtype=float)[None, :]
        if a.size and b.size:
            per_task.append(float(((a > b) + 0.5 * (a == b)).mean()))
    return float(np.mean(per_task)) if per_task else float("nan")
