"""Study tables computed from the stored curves: final performance, regret (Table 2), pairs, robust aggregates.

Column names are stable (they are the CSV exports' headers):
- ``final``: env, group, aggregation, mode, n, mean, ci_low, ci_high (95% t-interval over runs). The
  best-single baseline has aggregation ``best_single``; its one set of runs is listed under every mode of
  the study, since a single member acts the same in both modes. Random-ensemble studies add rows with group
  ``random``: every run of every random ensemble pooled (the paper's Swimmer numbers).
- ``regret``: mode, then one column per aggregation of the spec (Eq. 11 summed over envs and groups), one row
  per mode. ``regret_env`` / ``regret_groups_env`` (studies with ``td_units = ["scaled", "env"]``, else empty):
  the same with the weighted aggregations in their env-unit variants, Eq. 11 normalised over that set.
- ``regret_groups``: env, group, mode, then one column per aggregation: Eq. 11 within that one (env, group)
  cell, so each ``regret`` row is the sum of its mode's ``regret_groups`` rows (empty where a cell is missing
  an aggregation).
- ``paired``: env, mode, a, b, unit, n, mean_a, mean_b, mean_diff, ci_low, ci_high: differences a - b over
  matched units (:func:`paired_comparison`, which the dashboard's paired chart also shows).
- ``paired_groups``: env, group, mode, a, b, unit, n, mean_a, mean_b, mean_diff, ci_low, ci_high: ``paired``
  within each group (matched runs of one fixed group; not for random-ensemble studies, whose groups hold one
  ensemble each).
- ``credit``: env, group, aggregation, mode, n, members, good, uniform_good, w_good, w_good_ci_low,
  w_good_ci_high, choice_good, min_scale, w_min_scale, w_min_scale_ci_low, w_min_scale_ci_high, choice_min_scale:
  where the weighted aggregations put their credit (:func:`credit_table`).
- ``robust``: mode, aggregation, n, iqm, iqm_ci_low, iqm_ci_high, p_improve_vs_average (strata: env x group;
  random-ensemble studies: env, every random ensemble pooled).
- ``curves``: run_id, env, group, aggregation, mode, seed, kind (test|train), episode, step, return.
- ``weights``: run_id, env, group, aggregation, mode, seed, step, member, algo, weight, choices, mean_abs_td.
- ``tuning`` and ``trials``: a tuning study's tuning curves and trials (:mod:`wqe.analysis.tuning`; empty for
  other studies).
A run's performance is the mean return of its last ``metric_window`` tests after step 0, recomputed from its
stored points (:func:`wqe.analysis.runs.run_performances`).

Every function here is a pure function of records (:mod:`wqe.analysis.runs`) or of rows computed from them:
none opens a session or runs a query. Loading them, the export registry and CSV writing are in
:mod:`wqe.analysis.exports`.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Iterator, Literal, Mapping, Optional, Sequence

from wqe.analysis.runs import EnsembleRecord, EpisodeRecord, PointRecord, RunPerf, RunRecord, StudyRecords
from wqe.analysis.stats import (Estimate, cell_regret, mean_ci, paired_difference, probability_of_improvement,
                                relative_regret, stratified_bootstrap_ci)
from wqe.measure import performance_window
from wqe.stored_spec import StoredSpec
from wqe.vocab import BEST_SINGLE, ENV_TD, RANDOM_PREFIX, WEIGHTED_STRATEGIES, RunStatus, strategy_of

FINAL_COLUMNS = ["env", "group", "aggregation", "mode", "n", "mean", "ci_low", "ci_high"]
PAIRED_GROUP_COLUMNS = ["env", "group", "mode", "a", "b", "unit", "n", "mean_a", "mean_b", "mean_diff", "ci_low",
                        "ci_high"]
CREDIT_COLUMNS = ["env", "group", "aggregation", "mode", "n", "members", "good", "uniform_good", "w_good", "w_good_ci_low",
                  "w_good_ci_high", "choice_good", "min_scale", "w_min_scale", "w_min_scale_ci_low",
                  "w_min_scale_ci_high", "choice_min_scale"]
PAIRED_COLUMNS = ["env", "mode", "a", "b", "unit", "n", "mean_a", "mean_b", "mean_diff", "ci_low", "ci_high"]
ROBUST_COLUMNS = ["mode", "aggregation", "n", "iqm", "iqm_ci_low", "iqm_ci_high", "p_improve_vs_average"]
CURVE_COLUMNS = ["run_id", "env", "group", "aggregation", "mode", "seed", "kind", "episode", "step", "return"]
RANDOM_POOL = "random"  # the group name of the pooled random-ensemble rows
WEIGHT_COLUMNS = ["run_id", "env", "group", "aggregation", "mode", "seed", "step", "member", "algo", "weight", "choices",
                  "mean_abs_td"]


def regret_aggregations(spec: StoredSpec, env_td: bool = False) -> list[str]:
    """The aggregations Eq. 11 compares: the spec's (the paper's set); ``env_td``: the same set with each
    weighted one in its env-unit TD variant (``STRATEGY@env``), for a study that runs both units."""
    return [a + ENV_TD if env_td and a in WEIGHTED_STRATEGIES else a for a in spec.aggregations]


def final_table(perfs: list[RunPerf], modes: list[str]) -> list[dict[str, Any]]:
    """Mean and 95% CI per cell (env, group, aggregation, mode)."""
    cells: dict[tuple[str, str, str, str], list[float]] = defaultdict(list)
    for p in perfs:
        cells[(p.env, p.group, p.aggregation, p.mode)].append(p.performance)
    rows = []
    for (env, group, agg, mode), vals in sorted(cells.items()):
        est = mean_ci(vals)
        for m in (modes if agg == BEST_SINGLE else [mode]):
            rows.append(dict(env=env, group=group, aggregation=agg, mode=m, n=est.n, mean=est.mean,
                             ci_low=est.ci_low, ci_high=est.ci_high))
    return rows


def _cell_means(final: list[dict[str, Any]], mode: str) -> dict[tuple[str, str], dict[str, float]]:
    """``{(env, group): {aggregation: mean}}`` of one mode's final rows (best single and the random pool left out)."""
    perf: dict[tuple[str, str], dict[str, float]] = defaultdict(dict)
    for r in final:
        if r["mode"] == mode and r["aggregation"] != BEST_SINGLE and r["group"] != RANDOM_POOL:
            perf[(r["env"], r["group"])][r["aggregation"]] = r["mean"]
    return perf


def regret_table(final: list[dict[str, Any]], modes: list[str], aggregations: list[str]) -> list[dict[str, Any]]:
    """Table 2: average relative regret (Eq. 11) per training mode and aggregation (best-single excluded).

    A cell counts once every one of ``aggregations`` has finished runs in it; with no such cell yet a mode's
    regret is NaN (unknown) rather than 0.
    """
    rows = []
    for mode in modes:
        reg = relative_regret(_cell_means(final, mode), aggregations)
        rows.append({"mode": mode, **{a: reg.get(a, float("nan")) for a in aggregations}})
    return rows


def regret_groups_table(final: list[dict[str, Any]], modes: list[str],
                        aggregations: list[str]) -> list[dict[str, Any]]:
    """Eq. 11 per (env, group, mode) cell, a column per aggregation: the terms that :func:`regret_table` sums."""
    rows = []
    for mode in modes:
        for (env, group), reg in sorted(cell_regret(_cell_means(final, mode), aggregations).items()):
            rows.append({"env": env, "group": group, "mode": mode, **reg})
    return sorted(rows, key=lambda r: (r["env"], r["group"], modes.index(r["mode"])))


PairUnit = Literal["ensemble", "run"]


@dataclass
class PairPoint:
    """One pairing unit's performance under aggregations a and b (``replicate`` is None for an ensemble)."""

    group: str
    replicate: Optional[int]
    runs: int
    a: float
    b: float


@dataclass
class Paired:
    """Aggregations a and b compared on the same units: the points, each side's mean and the paired a - b."""

    env: str
    mode: str
    a: str
    b: str
    unit: PairUnit
    points: list[PairPoint]
    est_a: Estimate
    est_b: Estimate
    diff: Estimate


def pair_unit(spec: StoredSpec) -> PairUnit:
    """The pairing unit of a study: its ensembles when they are random draws, else its runs (ensemble, seed)."""
    return "ensemble" if spec.random_members else "run"


def paired_comparison(perfs: list[RunPerf], env: str, mode: str, a: str, b: str,
                      unit: Optional[PairUnit] = None) -> Paired:
    """Aggregations a and b on the same ensembles of ``env`` in ``mode``, matched by ensemble and replicate.

    Runs are matched by (ensemble, replicate): the same ensemble with the same seed, i.e. common random numbers.
    ``unit="run"`` takes each matched run pair as one unit (preset and inline groups: fixed groups whose only
    randomness is the seed). ``unit="ensemble"`` first averages each ensemble's matched replicates under a and
    under b, so an ensemble is one unit however many replicates it ran (random ensembles: a sample of
    ensembles, and replicates of one ensemble are not independent draws of it). The default is "ensemble" when
    the groups are random ensembles (``random-*``), else "run".
    """
    xa: dict[tuple[str, int], float] = {}
    xb: dict[tuple[str, int], float] = {}
    for p in perfs:
        if p.env == env and p.mode == mode and math.isfinite(p.performance) and p.aggregation in (a, b):
            for agg, x in ((a, xa), (b, xb)):  # a == b pairs a run with itself
                if p.aggregation == agg:
                    x[(p.group, p.replicate)] = p.performance
    keys = sorted(set(xa) & set(xb))
    if unit is None:
        unit = "ensemble" if keys and all(g.startswith(RANDOM_PREFIX) for g, _ in keys) else "run"
    if unit == "run":
        points = [PairPoint(g, r, 1, xa[(g, r)], xb[(g, r)]) for g, r in keys]
    else:
        by: dict[str, list[tuple[str, int]]] = defaultdict(list)
        for k in keys:
            by[k[0]].append(k)
        points = [PairPoint(g, None, len(ks), sum(xa[k] for k in ks) / len(ks), sum(xb[k] for k in ks) / len(ks))
                  for g, ks in sorted(by.items())]
    pa, pb = [p.a for p in points], [p.b for p in points]
    return Paired(env, mode, a, b, unit, points, mean_ci(pa), mean_ci(pb),
                  paired_difference(pa, pb) if points else mean_ci([]))


def paired_table(perfs: list[RunPerf], aggregations: list[str],
                 unit: Optional[PairUnit] = None) -> list[dict[str, Any]]:
    """Per env and mode, for each pair of aggregations: :func:`paired_comparison`'s mean difference and CI."""
    rows = []
    envs_modes = sorted({(p.env, p.mode) for p in perfs if p.aggregation != BEST_SINGLE})
    for env, mode in envs_modes:
        for i, a in enumerate(aggregations):
            for b in aggregations[i + 1:]:
                c = paired_comparison(perfs, env, mode, a, b, unit)
                if not c.points:
                    continue
                rows.append(dict(env=env, mode=mode, a=a, b=b, unit=c.unit, n=c.diff.n, mean_a=c.est_a.mean,
                                 mean_b=c.est_b.mean, mean_diff=c.diff.mean, ci_low=c.diff.ci_low,
                                 ci_high=c.diff.ci_high))
    return rows


def paired_groups_table(perfs: list[RunPerf], aggregations: list[str]) -> list[dict[str, Any]]:
    """:func:`paired_table` within each (env, group): matched runs (same group, same seed) of one fixed group."""
    rows = []
    for group in sorted({p.group for p in perfs if p.aggregation != BEST_SINGLE and not p.group.startswith(RANDOM_PREFIX)}):
        for r in paired_table([p for p in perfs if p.group == group], aggregations, "run"):
            rows.append({"env": r["env"], "group": group, **{k: v for k, v in r.items() if k != "env"}})
    return sorted(rows, key=lambda r: (r["env"], r["group"], r["mode"]))


CreditKey = tuple[str, str, str, str]  # env, group, aggregation, mode
#: A cell's ensemble shape: members, good members, the smallest reward scale, whether not all share it.
CreditShape = tuple[int, int, float, bool]


def credit_table(data: StudyRecords) -> list[dict[str, Any]]:
    """Where W puts the credit, per (env, group, aggregation, mode) of the weighted aggregations.

    Per done run, from its last test point: ``w_good``, the final W (Eq. 8) summed over the members whose role
    is good; ``w_min_scale``, the same over the members with the group's smallest reward scale (empty when all
    members share it, where it is 1 by definition). ``choice_good`` / ``choice_min_scale``: the fraction of the
    greedy test actions (Eq. 9's argmax member) those members chose over the performance window
    (:func:`wqe.measure.performance_window`). Means and 95% t-intervals over runs; ``uniform_good`` is the good
    members' share under a uniform W (n_good / n), the no-learning reference. The two shares tell "W finds the
    good member" from "W finds the smallest reward scale" where the two differ (a bad member with the smallest
    scale).
    """
    cells: dict[CreditKey, list[tuple[float, float, float, float]]] = defaultdict(list)
    shape: dict[CreditKey, CreditShape] = {}
    for r in data.runs:
        if r.status != RunStatus.done or strategy_of(r.aggregation) not in WEIGHTED_STRATEGIES:
            continue
        ensemble = data.ensembles.get(r.ensemble_id)
        cfgs, pts = (ensemble.members if ensemble else ()), data.points_of(r.id)
        if not cfgs or not pts:
            continue
        key = (r.env, r.group, r.aggregation, r.mode)
        shape[key], credit = _run_credit(cfgs, pts, data.spec.metric_window)
        cells[key].append(credit)
    return [_credit_row(key, vals, shape[key]) for key, vals in sorted(cells.items())]


def _run_credit(cfgs: Sequence[Mapping[str, Any]], pts: Sequence[PointRecord],
                window: int) -> tuple[CreditShape, tuple[float, float, float, float]]:
    """One run's ensemble shape, and its final W and window action shares of the good members and of the
    members with the smallest reward scale."""
    good = [i for i, c in enumerate(cfgs) if c.get("role") == "good"]
    scales = [float(c.get("reward_scale", 1.0)) for c in cfgs]
    smallest = min(scales)
    low = [i for i, sc in enumerate(scales) if sc == smallest]
    last = pts[-1].weights
    tail = performance_window(pts, window)  # the tests the run's performance averages
    total = sum(sum(p.choices) for p in tail)

    def chose(idx: list[int]) -> float:
        return sum(p.choices[i] for p in tail for i in idx) / total if total else float("nan")

    return ((len(cfgs), len(good), smallest, len(low) < len(cfgs)),
            (sum(last[i] for i in good), chose(good), sum(last[i] for i in low), chose(low)))


def _credit_row(key: CreditKey, vals: list[tuple[float, float, float, float]], shape: CreditShape) -> dict[str, Any]:
    """A credit row: means and 95% t-intervals over the cell's runs (NaN where the share is undefined)."""
    n_members, n_good, min_scale, distinct = shape
    wg, wl = mean_ci([v[0] for v in vals]), mean_ci([v[2] for v in vals])
    nan = float("nan")
    return dict(zip(("env", "group", "aggregation", "mode"), key), n=len(vals), members=n_members,
                good=n_good, uniform_good=n_good / n_members,
                w_good=wg.mean if n_good else nan, w_good_ci_low=wg.ci_low if n_good else nan,
                w_good_ci_high=wg.ci_high if n_good else nan,
                choice_good=sum(v[1] for v in vals) / len(vals) if n_good else nan, min_scale=min_scale,
                w_min_scale=wl.mean if distinct else nan, w_min_scale_ci_low=wl.ci_low if distinct else nan,
                w_min_scale_ci_high=wl.ci_high if distinct else nan,
                choice_min_scale=sum(v[3] for v in vals) / len(vals) if distinct else nan)


def robust_table(perfs: list[RunPerf], modes: list[str], aggregations: list[str],
                 pool_random: bool = False) -> list[dict[str, Any]]:
    """IQM with a stratified-bootstrap CI (strata: env x group) and P(improvement over average).

    ``pool_random``: random ensembles are draws from one distribution, so their strata are the envs (every
    ``random-*`` group of an env pooled, as the ``random`` rows of the final table); per ensemble, a stratum
    would hold one run per aggregation and normalise every score to 0 or 1."""
    def key(p: RunPerf) -> tuple[str, str]:
        return (p.env, RANDOM_POOL) if pool_random and p.group.startswith(RANDOM_PREFIX) else (p.env, p.group)

    perfs = [p for p in perfs if p.aggregation in aggregations]
    rows = []
    for mode in modes:
        strata_keys = sorted({key(p) for p in perfs if p.mode == mode and p.aggregation != BEST_SINGLE})

        def strata(agg: str) -> list[list[float]]:
            # Scores are normalised per stratum to [0, 1] by the min and max over every run in it, as rliable
            # normalises per task, so envs with different reward scales mix fairly.
            out = []
            for k in strata_keys:
                allv = [p.performance for p in perfs if p.mode == mode and key(p) == k]
                lo, hi = min(allv), max(allv)
                vals = [p.performance for p in perfs if p.mode == mode and p.aggregation == agg and key(p) == k]
                out.append([(v - lo) / (hi - lo) if hi > lo else 0.5 for v in vals])
            return out

        base = strata("average") if "average" in aggregations else None
        for agg in aggregations:
            s = strata(agg)
            est = stratified_bootstrap_ci(s)
            poi = probability_of_improvement(s, base) if base is not None and agg != "average" else float("nan")
            rows.append(dict(mode=mode, aggregation=agg, n=est.n, iqm=est.mean, iqm_ci_low=est.ci_low,
                             iqm_ci_high=est.ci_high, p_improve_vs_average=poi))
    return rows


def run_meta(r: RunRecord) -> dict[str, Any]:
    """A run's leading columns in the long-format tables (curves, weights)."""
    return dict(run_id=r.id, env=r.env, group=r.group, aggregation=r.aggregation, mode=r.mode, seed=r.seed)


def curve_test_row(meta: dict[str, Any], tp: PointRecord) -> dict[str, Any]:
    """One test point as a row of the curves table."""
    return {**meta, "kind": "test", "episode": tp.episode, "step": tp.step, "return": tp.ret}


def curve_train_row(meta: dict[str, Any], er: EpisodeRecord) -> dict[str, Any]:
    """One training episode as a row of the curves table."""
    return {**meta, "kind": "train", "episode": er.episode, "step": er.step, "return": er.ret}


def curve_rows(data: StudyRecords) -> Iterator[dict[str, Any]]:
    """Long-format learning curves: every test point and every training episode of every run (the episodes
    are those loaded with ``data``)."""
    meta = {r.id: run_meta(r) for r in data.runs}
    for r in data.runs:
        for tp in data.points_of(r.id):
            yield curve_test_row(meta[r.id], tp)
    for er in data.episodes:
        yield curve_train_row(meta[er.run_id], er)


def member_algos(ensemble: Optional[EnsembleRecord]) -> list[str]:
    """Each member's learner, in member order (none for an ensemble not loaded)."""
    return [c.get("algo", "ddpg") for c in ensemble.members] if ensemble else []


def weight_point_rows(meta: dict[str, Any], algos: Sequence[str], tp: PointRecord) -> Iterator[dict[str, Any]]:
    """One test point of a run (its :func:`run_meta` columns ``meta``) as rows of the weights table, one per
    member."""
    for i, w in enumerate(tp.weights):
        yield {**meta, "step": tp.step, "member": i, "algo": algos[i] if i < len(algos) else "ddpg",
               "weight": w, "choices": tp.choices[i], "mean_abs_td": tp.mean_abs_td[i]}


def weight_rows(data: StudyRecords) -> Iterator[dict[str, Any]]:
    """Long-format W traces, action-choice counts and mean |TD| per member at every test point."""
    for r in data.runs:
        meta, algos = run_meta(r), member_algos(data.ensembles.get(r.ensemble_id))
        for tp in data.points_of(r.id):
            yield from weight_point_rows(meta, algos, tp)


def pooled_random_rows(perfs: list[RunPerf], modes: list[str]) -> list[dict[str, Any]]:
    """Per env, aggregation and mode: mean and CI over all random ensembles (group ``random``)."""
    pooled = [RunPerf(p.run_id, p.env, RANDOM_POOL, p.aggregation, p.mode, p.seed, p.replicate, p.performance)
              for p in perfs if p.group.startswith(RANDOM_PREFIX)]
    return final_table(pooled, modes)


SUMMARY_TABLES = ("final", "regret", "regret_groups", "paired", "robust")


REGRET_TABLES = ("regret", "regret_groups", "regret_env", "regret_groups_env")


def summary_tables(spec: StoredSpec, perfs: list[RunPerf],
                   names: Sequence[str] = SUMMARY_TABLES) -> dict[str, list[dict[str, Any]]]:
    """The named summary tables of a study from its done runs' performances (all of them by default); only
    those asked for are computed."""
    modes, aggs, unit = list(spec.modes), spec.aggregation_labels(), pair_unit(spec)
    out: dict[str, list[dict[str, Any]]] = {}
    if {"final", *REGRET_TABLES} & set(names):
        final = final_table(perfs, modes)
        if unit == "ensemble":  # a random-ensemble study
            final = final + pooled_random_rows(perfs, modes)
        out["final"] = final
        # Eq. 11 normalises over the aggregations compared: the spec's set (Table 2's), and, with both TD units,
        # the same set with the weighted ones in env units; never all at once.
        for suffix, env_td in (("", False), ("_env", True)):
            if env_td and not spec.has_env_td:
                out["regret_env"], out["regret_groups_env"] = [], []
                continue
            if "regret" + suffix in names:
                out["regret" + suffix] = regret_table(final, modes, regret_aggregations(spec, env_td))
            if "regret_groups" + suffix in names:
                out["regret_groups" + suffix] = regret_groups_table(final, modes, regret_aggregations(spec, env_td))
    if "paired" in names:
        out["paired"] = paired_table(perfs, aggs, unit)
    if "paired_groups" in names:
        out["paired_groups"] = paired_groups_table(perfs, aggs)  # [] for random studies: no fixed groups
    if "robust" in names:  # the bootstrap: the costly one
        out["robust"] = robust_table(perfs, modes, aggs, pool_random=unit == "ensemble")
    return {k: out[k] for k in names}
