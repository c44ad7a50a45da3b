"""How many paired runs a comparison needs: the power of the paired t-test, solved exactly, and a study's plan.

The paired t-test of the ``paired`` tables (:func:`wqe.analysis.stats.t_test_p`) with n pairs whose differences
have mean ``effect`` and standard deviation ``sd`` rejects "no difference" (two-sided, level alpha) with
probability ``P(|T| > t_{1 - alpha/2, n - 1})``, T noncentral t with n - 1 degrees of freedom and noncentrality
``effect * sqrt(n) / sd``. :func:`pairs_needed` finds the smallest n whose power reaches a target,
:func:`detectable_effect` the smallest effect that n pairs detect with it, and :func:`plan_rows` applies both to
the rows of a study's paired table, whose ``sd_diff`` is the spread a pilot or finished study measured.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence

from scipy import optimize
from scipy import stats as sps

#: :func:`pairs_needed` gives up (None) past this many pairs.
MOST_PAIRS = 10**7
PLAN_COLUMNS = ["env", "group", "mode", "a", "b", "unit", "n", "mean_diff", "sd_diff", "effect", "power_now",
                "pairs_needed", "detectable"]


def paired_t_power(n: int, effect: float, sd: float, alpha: float = 0.05) -> float:
    """Power of the two-sided paired t-test at level ``alpha`` with ``n`` pairs, true mean difference ``effect``
    and standard deviation of the differences ``sd`` (the noncentral t, exactly); NaN below 2 pairs."""
    if n < 2 or not math.isfinite(sd):
        return float("nan")
    if sd == 0:  # no spread: any difference is certain, none is a test of level alpha
        return 1.0 if effect != 0 else alpha
    df, nc = n - 1, abs(effect) * math.sqrt(n) / sd
    crit = sps.t.ppf(1 - alpha / 2, df)
    # P(T < -crit) as P(-T > crit), -T noncentral with -nc: scipy's nct.cdf is NaN at some points deep in the
    # lower tail (values below 1e-16), its sf there is not
    return float(sps.nct.sf(crit, df, nc) + sps.nct.sf(crit, df, -nc))


def check_targets(power: float, alpha: float) -> None:
    """A ValueError unless 0 < alpha < power < 1 (a test has power alpha at no effect, so less is no target)."""
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must lie between 0 and 1 (got {alpha})")
    if not alpha < power < 1:
        raise ValueError(f"power must lie between alpha ({alpha}) and 1 (got {power})")


def pairs_needed(effect: float, sd: float, power: float = 0.8, alpha: float = 0.05,
                 most: int = MOST_PAIRS) -> Optional[int]:
    """The fewest pairs (at least 2) whose paired t-test detects ``effect`` with ``power``; None past ``most``
    (or with no spread known). Power grows with n, so a doubling search then bisection finds the first n."""
    check_targets(power, alpha)
    if not math.isfinite(sd) or effect == 0:
        return None

    def enough(n: int) -> bool:
        return paired_t_power(n, effect, sd, alpha) >= power

    hi = 2
    while not enough(hi):
        if hi >= most:
            return None
        hi = min(2 * hi, most)
    lo = max(2, hi // 2)  # enough(lo - 1) is false, or lo = 2
    if enough(lo):
        return lo
    while hi - lo > 1:  # enough(hi), not enough(lo)
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if enough(mid) else (mid, hi)
    return hi


def detectable_effect(n: int, sd: float, power: float = 0.8, alpha: float = 0.05) -> float:
    """The smallest mean difference that ``n`` pairs detect with ``power`` (paired t-test, two-sided, level
    ``alpha``); NaN below 2 pairs or with no spread known, 0 with no spread at all."""
    check_targets(power, alpha)
    if n < 2 or not math.isfinite(sd):
        return float("nan")
    if sd == 0:
        return 0.0

    def short(z: float) -> float:  # z: the effect in units of sd
        return paired_t_power(n, z, 1.0, alpha) - power

    hi = 1.0
    while short(hi) < 0:  # power(0) = alpha < power: a root lies in (0, hi]
        hi *= 2
    return float(optimize.brentq(short, 0.0, hi, xtol=1e-12, rtol=1e-12)) * sd


def plan_rows(rows: Sequence[Mapping[str, Any]], effect: float, power: float = 0.8,
              alpha: float = 0.05) -> list[dict[str, Any]]:
    """Per row of a paired table (its ``n`` and ``sd_diff``): the power it has now against ``effect``, the pairs
    it needs for ``power``, and the effect its current pairs detect with that power."""
    check_targets(power, alpha)
    out = []
    for r in rows:
        n, sd = int(r["n"]), float(r["sd_diff"])
        out.append({"env": r["env"], "group": r.get("group"), "mode": r["mode"], "a": r["a"], "b": r["b"],
                    "unit": r["unit"], "n": n, "mean_diff": r["mean_diff"], "sd_diff": sd, "effect": effect,
                    "power_now": paired_t_power(n, effect, sd, alpha),
                    "pairs_needed": pairs_needed(effect, sd, power, alpha),
                    "detectable": detectable_effect(n, sd, power, alpha)})
    return out
