"""The paper's statistics and the robust aggregates the field now expects: pure functions over arrays.

- :func:`mean_ci`: mean and a Student-t 95% confidence interval over runs (the paper's CI over 30 or 10 runs;
  with few runs the t quantile is honest where 1.96 is not).
- :func:`cell_regret`: Eq. 11's relative regret within each (env, group) cell; :func:`relative_regret`
  sums it over envs and groups (Table 2).
- :func:`paired_difference`: mean and CI of per-ensemble differences between two aggregations;
  :func:`t_test_p`: the two-sided p-value of the paired t-test behind that interval; :func:`holm`:
  Holm-Bonferroni adjusted p-values over one family.
- :func:`tost_welch`: an ensemble against the best single member, Welch's unpaired difference with Schuirmann's
  two one-sided tests (TOST) at an equivalence margin, and a verdict.
- :func:`regret_replicates`: Eq. 11 per cell under a bootstrap of runs within each aggregation's cell;
  :func:`lowest_share`: each aggregation's share of the replicates where it has the lowest regret.
- :func:`iqm`, :func:`stratified_bootstrap_ci`, :func:`probability_of_improvement`: rliable's aggregates
  (Agarwal et al., 2021).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import Callable, Mapping, Optional, Sequence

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


def t_test_p(x: Sequence[float]) -> float:
    """Two-sided p-value of Student's one-sample t-test of mean 0 over the finite values: with paired
    differences, the paired t-test whose 95% interval :func:`paired_difference` gives (p < 0.05 exactly when
    that interval excludes 0). NaN below two values, or when every difference is 0."""
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    if a.size < 2:
        return float("nan")
    m, sd = float(a.mean()), float(a.std(ddof=1))
    if sd == 0:  # every difference the same: certain unless that difference is 0
        return float("nan") if m == 0 else 0.0
    return float(2 * sps.t.sf(abs(m) / (sd / np.sqrt(a.size)), a.size - 1))


def holm(p: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values of one family (Holm 1979), in the input's order.

    The i-th smallest of m p-values becomes ``max_{j <= i} min(1, (m - j + 1) p_(j))``: rejecting every
    hypothesis whose adjusted p is at most alpha is Holm's step-down procedure, which keeps the probability of
    any false rejection in the family at most alpha. A NaN p-value (no test) is no member of the family and
    stays NaN.
    """
    a = [float(v) for v in p]
    order = sorted((i for i, v in enumerate(a) if np.isfinite(v)), key=lambda i: a[i])
    out = [float("nan")] * len(a)
    running = 0.0
    for j, i in enumerate(order):  # j = 0 is the smallest: multiplier m
        running = max(running, min(1.0, (len(order) - j) * a[i]))
        out[i] = running
    return out


#: The verdicts of :func:`tost_welch`.
VERDICTS = ("equivalent", "better", "worse", "inconclusive")


@dataclass(frozen=True)
class Equivalence:
    """x against y: Welch's difference of means with its 1 - 2 alpha and 1 - alpha intervals, the TOST p-value
    at ``margin``, the two-sided p-value of no difference, and the verdict (:data:`VERDICTS`)."""

    n_x: int
    n_y: int
    diff: float
    margin: float
    ci90_low: float
    ci90_high: float
    ci_low: float
    ci_high: float
    p_tost: float
    p_value: float
    verdict: str


def finite_sd(values: Sequence[float]) -> float:
    """Sample SD (ddof 1) of the finite values, as mean_ci and t_test_p count them (a done run without a test
    point has a NaN performance); NaN with fewer than two."""
    finite = [float(v) for v in values if math.isfinite(v)]
    return statistics.stdev(finite) if len(finite) > 1 else float("nan")  # the value the tables gave before


def tost_welch(x: Sequence[float], y: Sequence[float], margin: float, alpha: float = 0.05) -> Equivalence:
    """Is mean(x) - mean(y) within ``margin`` of 0? Two one-sided Welch t-tests (Schuirmann 1987; Lakens 2017).

    d = mean(x) - mean(y) with Welch's standard error and Welch-Satterthwaite degrees of freedom (unequal
    variances, unpaired samples). TOST rejects both H0: d <= -margin and H0: d >= +margin at ``alpha``
    (p_tost, the larger of the two p-values, below alpha): exactly when the 1 - 2 alpha (90%) interval lies
    inside (-margin, +margin). Verdict: ``equivalent`` if TOST rejects (whether or not d also differs from 0: a
    difference smaller than the margin is what equivalence means); else ``better`` or ``worse`` if the
    two-sided Welch test rejects d = 0 at alpha (the 1 - alpha interval above or below 0); else
    ``inconclusive``, which an interval that includes 0 but reaches past a margin is (no evidence of a
    difference is no evidence of equivalence). Fewer than two finite values on a side: inconclusive, NaN numbers.
    """
    a, b = (np.asarray(v, dtype=float) for v in (x, y))
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    nan = float("nan")
    if a.size < 2 or b.size < 2 or not np.isfinite(margin):
        return Equivalence(int(a.size), int(b.size), float(a.mean()) - float(b.mean()) if a.size and b.size else nan,
                           float(margin), nan, nan, nan, nan, nan, nan, "inconclusive")
    d = float(a.mean() - b.mean())
    va, vb = float(a.var(ddof=1)) / a.size, float(b.var(ddof=1)) / b.size
    se = np.sqrt(va + vb)
    # Welch-Satterthwaite; no spread at all on either side: the difference is known, the normal limit.
    df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1)) if se > 0 else np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        p_lower = float(sps.t.sf(np.divide(d + margin, se), df))  # H0: d <= -margin
        p_upper = float(sps.t.cdf(np.divide(d - margin, se), df))  # H0: d >= +margin
        p_value = float(2 * sps.t.sf(np.divide(abs(d), se), df))
    h90, h95 = float(sps.t.ppf(1 - alpha, df) * se), float(sps.t.ppf(1 - alpha / 2, df) * se)
    p_tost = float(np.max([p_lower, p_upper]))  # NaN (0/0 at the margin) stays NaN: inconclusive
    verdict = ("equivalent" if p_tost < alpha else ("better" if d > 0 else "worse") if p_value < alpha
               else "inconclusive")
    return Equivalence(int(a.size), int(b.size), d, float(margin), d - h90, d + h90, d - h95, d + h95, p_tost,
                       p_value, verdict)


def regret_replicates(runs: Mapping[str, Sequence[float]], aggregations: Sequence[str], reps: int,
                      rng: np.random.Generator) -> Optional[np.ndarray]:
    """Eq. 11 within one cell under ``reps`` bootstrap replicates, shape (reps, len(aggregations)).

    ``runs[aggregation]`` holds the performances of the cell's runs under that aggregation. Each replicate
    resamples every aggregation's finite runs with replacement (as many as it has, independently of the
    others), takes their means and applies :func:`cell_regret`'s formula to them: a cell's regret as it might
    have come out with other runs. Drawn in ``aggregations`` order from ``rng``; None when an aggregation has
    no finite run (an incomplete cell, which Eq. 11 skips).
    """
    vals = [np.asarray(runs.get(k, ()), dtype=float) for k in aggregations]
    vals = [v[np.isfinite(v)] for v in vals]
    if not vals or any(v.size == 0 for v in vals):
        return None
    means = np.stack([v[rng.integers(0, v.size, (reps, v.size))].mean(axis=1) for v in vals], axis=1)
    hi, lo = means.max(axis=1, keepdims=True), means.min(axis=1, keepdims=True)
    span = hi - lo
    return np.where(span > 0, np.abs(hi - means) / np.where(span > 0, span, 1.0), 0.0)


def lowest_share(replicates: np.ndarray) -> np.ndarray:
    """Per column (aggregation), the share of rows (replicates) where it has the lowest value; a tie splits
    its row equally among the tied columns (within 1e-9, rounding), so the shares sum to 1."""
    low = replicates.min(axis=1, keepdims=True)
    tied = np.isclose(replicates, low, rtol=0.0, atol=1e-9)
    return (tied / tied.sum(axis=1, keepdims=True)).mean(axis=0)


def iqm(x: Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy's 25% trimmed mean)."""
    a = np.asarray(x, dtype=float).ravel()
    if not a.size:
        return float("nan")
    # scipy.stats.trim_mean(a, 0.25) written out (the same cut, partition and mean, so the same number): scipy's
    # own call costs about a millisecond of argument handling, and the bootstraps call this thousands of times.
    low = int(0.25 * a.size)
    return float(np.partition(a, (low, a.size - low - 1))[low:a.size - low].mean())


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
