"""Eq. 11's relative regret as tables (Table 2 and its per-cell terms), each with a bootstrap of the runs.

A regret is a function of cell means, and those are noisy: :func:`regret_bootstrap` redraws each cell's runs
(with replacement, within each (env, group, aggregation, mode) cell, :data:`REGRET_REPS` times from a generator
seeded by the cell's name) and recomputes Eq. 11, so each regret gets a 95% percentile interval and each
aggregation ``p_lowest``, its share of the replicates in which it has the lowest regret (ties split).
Pure functions of the final table's rows and the runs' performances (:class:`wqe.analysis.runs.RunPerf`).
"""

from __future__ import annotations

import zlib
from collections import defaultdict
from typing import Any, Optional, Sequence

import numpy as np

from wqe.analysis.runs import RunPerf
from wqe.analysis.stats import CellKey, cell_regret, lowest_share, regret_replicates, relative_regret
from wqe.vocab import BEST_SINGLE, RANDOM_POOL

#: Bootstrap replicates and seed of the regret intervals and p_lowest: fixed, so a table is the same each time.
REGRET_REPS = 2000
REGRET_SEED = 0
#: The per-aggregation statistics a regret table adds after its point columns (``AGG_ci_low`` ...).
REGRET_STATS = ("ci_low", "ci_high", "p_lowest")


def _cell_means(final: list[dict[str, Any]], mode: str) -> dict[tuple[str, str], dict[str, float]]:
    """``{(env, group): {aggregation: mean}}`` of one mode's final rows (best single and the random pool left out)."""
    perf: dict[tuple[str, str], dict[str, float]] = defaultdict(dict)
    for r in final:
        if r["mode"] == mode and r["aggregation"] != BEST_SINGLE and r["group"] != RANDOM_POOL:
            perf[(r["env"], r["group"])][r["aggregation"]] = r["mean"]
    return perf


def regret_stat_columns(aggregations: Sequence[str]) -> list[str]:
    """The bootstrap columns a regret table adds after its point columns: per aggregation its interval and
    p_lowest."""
    return [f"{a}_{stat}" for a in aggregations for stat in REGRET_STATS]


def cell_runs(perfs: list[RunPerf], mode: str) -> dict[CellKey, dict[str, list[float]]]:
    """``{(env, group): {aggregation: [performance of each run]}}`` of one mode (best single left out)."""
    runs: dict[CellKey, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for p in perfs:
        if p.mode == mode and p.aggregation != BEST_SINGLE and p.group != RANDOM_POOL:
            runs[(p.env, p.group)][p.aggregation].append(p.performance)
    return runs


def cell_rng(seed: int, env: str, group: str, mode: str) -> np.random.Generator:
    """The bootstrap generator of one (env, group, mode) cell, seeded from the seed and the cell's name: a cell's
    replicates are the same whatever other cells the study has (or has finished yet)."""
    return np.random.default_rng([seed, zlib.crc32(f"{env}\0{group}\0{mode}".encode())])


def regret_bootstrap(perfs: list[RunPerf], mode: str, aggregations: Sequence[str], reps: int = REGRET_REPS,
                     seed: int = REGRET_SEED) -> dict[CellKey, np.ndarray]:
    """Eq. 11 per complete cell of ``mode`` under ``reps`` bootstrap replicates (:func:`regret_replicates`:
    runs resampled within each (env, group, aggregation, mode) cell), shape (reps, aggregations); replicate b of
    every cell together is one bootstrap study, so their sum is replicate b of the mode's regret."""
    out = {}
    for key, runs in sorted(cell_runs(perfs, mode).items()):
        reps_k = regret_replicates(runs, aggregations, reps, cell_rng(seed, *key, mode))
        if reps_k is not None:
            out[key] = reps_k
    return out


def regret_stats(replicates: Optional[np.ndarray], aggregations: Sequence[str]) -> dict[str, float]:
    """The bootstrap columns of one regret row from its replicates (reps, aggregations): the 95% percentile
    interval and p_lowest of each aggregation; NaN without replicates (no complete cell)."""
    if replicates is None:
        return {c: float("nan") for c in regret_stat_columns(aggregations)}
    lo, hi = np.quantile(replicates, [0.025, 0.975], axis=0)
    share = lowest_share(replicates)
    out: dict[str, float] = {}
    for i, a in enumerate(aggregations):
        out.update({f"{a}_ci_low": float(lo[i]), f"{a}_ci_high": float(hi[i]), f"{a}_p_lowest": float(share[i])})
    return out


def regret_table(final: list[dict[str, Any]], modes: list[str], aggregations: list[str],
                 perfs: Optional[list[RunPerf]] = None) -> list[dict[str, Any]]:
    """Table 2: average relative regret (Eq. 11) per training mode and aggregation (best-single excluded).

    A cell counts once every one of ``aggregations`` has finished runs in it; with no such cell yet a mode's
    regret is NaN (unknown) rather than 0. ``perfs``, the runs behind ``final``: each sum also gets its
    bootstrap interval and p_lowest (:func:`regret_bootstrap`, the replicates summed over the cells).
    """
    rows = []
    for mode in modes:
        reg = relative_regret(_cell_means(final, mode), aggregations)
        row = {"mode": mode, **{a: reg.get(a, float("nan")) for a in aggregations}}
        if perfs is not None:
            boots = list(regret_bootstrap(perfs, mode, aggregations).values())
            row.update(regret_stats(sum(boots) if boots else None, aggregations))
        rows.append(row)
    return rows


def regret_groups_table(final: list[dict[str, Any]], modes: list[str], aggregations: list[str],
                        perfs: Optional[list[RunPerf]] = None) -> list[dict[str, Any]]:
    """Eq. 11 per (env, group, mode) cell, a column per aggregation: the terms that :func:`regret_table` sums;
    ``perfs`` given, each with its bootstrap interval and p_lowest (the same replicates the sums add up)."""
    rows = []
    for mode in modes:
        boots = regret_bootstrap(perfs, mode, aggregations) if perfs is not None else {}
        for (env, group), reg in sorted(cell_regret(_cell_means(final, mode), aggregations).items()):
            row = {"env": env, "group": group, "mode": mode, **reg}
            if perfs is not None:
                row.update(regret_stats(boots.get((env, group)), aggregations))
            rows.append(row)
    return sorted(rows, key=lambda r: (r["env"], r["group"], modes.index(r["mode"])))
