"""Study tables computed from the stored curves: final performance, regret (Table 2), pairs, robust aggregates.

Column names are stable (they are the CSV exports' headers):
- ``final``: env, group, aggregation, mode, n, mean, ci_low, ci_high (95% t-interval over runs). The
  best-single baseline has aggregation ``best_single``; its one set of runs is listed under every mode of
  the study, since a single member acts the same in both modes. Random-ensemble studies add rows with group
  ``random``: every run of every random ensemble pooled (the paper's Swimmer numbers).
- ``regret``: mode, then one column per aggregation of the spec (Eq. 11 summed over envs and groups), one row
  per mode, then per aggregation ``AGG_ci_low``, ``AGG_ci_high`` (the sum's 95% percentile bootstrap interval)
  and ``AGG_p_lowest`` (the share of bootstrap replicates where it has the lowest regret), resampling runs
  within each (env, group, aggregation, mode) cell (:mod:`wqe.analysis.regret`). ``regret_env`` / ``regret_groups_env`` (studies with ``td_units = ["scaled", "env"]``, else empty):
  the same with the weighted aggregations in their env-unit variants, Eq. 11 normalised over that set.
- ``regret_groups``: env, group, mode, then one column per aggregation: Eq. 11 within that one (env, group)
  cell, so each ``regret`` row is the sum of its mode's ``regret_groups`` rows (empty where a cell is missing
  an aggregation); the same interval and p_lowest columns, for that cell's regret.
- ``paired``: env, mode, a, b, unit, n, mean_a, mean_b, mean_diff, ci_low, ci_high, sd_diff, p_value, p_holm:
  differences a - b over matched units (:func:`paired_comparison`, which the dashboard's paired chart also
  shows); p_value is the paired t-test behind the interval, p_holm Holm's adjustment over every row of the table.
- ``paired_groups``: env, group, mode, then ``paired``'s columns from a: ``paired`` within each group (matched
  runs of one fixed group; not for random-ensemble studies, whose groups hold one ensemble each); p_holm over
  every row of this table.
- ``equivalence``: env, group, aggregation, mode, n, mean, n_best, mean_best, diff, margin, margin_source,
  ci90_low, ci90_high, ci_low, ci_high, p_tost, p_value, verdict: each ensemble cell against the best single
  member's runs (:func:`equivalence_table`; empty without ``best_single``).
- ``credit`` and ``credit_curve``: where the weighted aggregations put their credit, at the end and over
  training (:mod:`wqe.analysis.credit`).
- ``robust``: mode, aggregation, n, iqm, iqm_ci_low, iqm_ci_high, p_improve_vs_average (strata: env x group;
  random-ensemble studies: env, every random ensemble pooled).
- ``runs``: run_id, env, group, aggregation, mode, replicate, seed, status, steps, performance, compute_seconds,
  precision: every run of the study, its performance as every table above computes it (empty unless done), so
  that any pooled number can be recomputed from the per-run numbers (:func:`run_rows`), and the precision it
  computed in (``auto`` resolved; empty until it ends).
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

from wqe.analysis.regret import regret_groups_table, regret_table
from wqe.analysis.runs import (EnsembleRecord, EpisodeRecord, PointRecord, RunPerf, RunRecord, StudyRecords,
                               run_performances)
from wqe.analysis.stats import (Estimate, finite_sd, holm, mean_ci, paired_difference, probability_of_improvement,
                                stratified_bootstrap_ci, t_test_p, tost_welch)
from wqe.stored_spec import StoredSpec
from wqe.vocab import BEST_SINGLE, ENV_TD, RANDOM_POOL, RANDOM_PREFIX, WEIGHTED_STRATEGIES, RunStatus

FINAL_COLUMNS = ["env", "group", "aggregation", "mode", "n", "mean", "ci_low", "ci_high"]
PAIRED_GROUP_COLUMNS = ["env", "group", "mode", "a", "b", "unit", "n", "mean_a", "mean_b", "mean_diff", "ci_low",
                        "ci_high", "sd_diff", "p_value", "p_holm"]
PAIRED_COLUMNS = ["env", "mode", "a", "b", "unit", "n", "mean_a", "mean_b", "mean_diff", "ci_low", "ci_high", "sd_diff",
                  "p_value", "p_holm"]
EQUIVALENCE_COLUMNS = ["env", "group", "aggregation", "mode", "n", "mean", "n_best", "mean_best", "diff", "margin",
                       "margin_source", "ci90_low", "ci90_high", "ci_low", "ci_high", "p_tost", "p_value", "verdict"]
#: The equivalence margin where the spec gives none: this fraction of |the best single member's mean| in the env.
EQUIVALENCE_FRACTION = 0.1
#: The level of the equivalence tests (TOST: a 90% interval inside the margin) and of better / worse (95%).
EQUIVALENCE_ALPHA = 0.05
ROBUST_COLUMNS = ["mode", "aggregation", "n", "iqm", "iqm_ci_low", "iqm_ci_high", "p_improve_vs_average"]
RUN_TABLE_COLUMNS = ["run_id", "env", "group", "aggregation", "mode", "replicate", "seed", "status", "steps",
                     "performance", "compute_seconds", "precision"]
CURVE_COLUMNS = ["run_id", "env", "group", "aggregation", "mode", "seed", "kind", "episode", "step", "return"]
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
    """Aggregations a and b compared on the same units: the points, each side's mean, the paired a - b with
    the standard deviation of the differences and the paired t-test's two-sided p-value."""

    env: str
    mode: str
    a: str
    b: str
    unit: PairUnit
    points: list[PairPoint]
    est_a: Estimate
    est_b: Estimate
    diff: Estimate
    sd_diff: float
    p_value: float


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
    d = [x - y for x, y in zip(pa, pb)]
    return Paired(env, mode, a, b, unit, points, mean_ci(pa), mean_ci(pb),
                  paired_difference(pa, pb) if points else mean_ci([]),
                  finite_sd(d), t_test_p(d))


def with_holm(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows with ``p_holm``: Holm's adjustment of their ``p_value`` over all of them, one family."""
    return [{**r, "p_holm": p} for r, p in zip(rows, holm([r["p_value"] for r in rows]))]


def paired_table(perfs: list[RunPerf], aggregations: list[str],
                 unit: Optional[PairUnit] = None) -> list[dict[str, Any]]:
    """Per env and mode, for each pair of aggregations: :func:`paired_comparison`'s mean difference, CI and
    paired t-test, and Holm's adjustment over every row (:func:`with_holm`)."""
    return with_holm(paired_rows(perfs, aggregations, unit))


def paired_rows(perfs: list[RunPerf], aggregations: list[str],
                unit: Optional[PairUnit] = None) -> list[dict[str, Any]]:
    """:func:`paired_table`'s rows before the Holm column."""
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
                                 ci_high=c.diff.ci_high, sd_diff=c.sd_diff, p_value=c.p_value))
    return rows


def paired_groups_table(perfs: list[RunPerf], aggregations: list[str]) -> list[dict[str, Any]]:
    """:func:`paired_table` within each (env, group): matched runs (same group, same seed) of one fixed group;
    Holm's family is every row of this table (all envs, groups and modes)."""
    rows = []
    for group in sorted({p.group for p in perfs if p.aggregation != BEST_SINGLE and not p.group.startswith(RANDOM_PREFIX)}):
        for r in paired_rows([p for p in perfs if p.group == group], aggregations, "run"):
            rows.append({"env": r["env"], "group": group, **{k: v for k, v in r.items() if k != "env"}})
    return with_holm(sorted(rows, key=lambda r: (r["env"], r["group"], r["mode"])))


def equivalence_table(perfs: list[RunPerf], margins: Mapping[str, Optional[float]],
                      alpha: float = EQUIVALENCE_ALPHA) -> list[dict[str, Any]]:
    """Each ensemble cell (env, group, aggregation, mode) against its env's best single member: does it reach it?

    d = the cell's mean - the best single's mean over their runs, unpaired (:func:`wqe.analysis.stats.tost_welch`:
    Welch, TOST at ``alpha`` and the margin, and the verdict): the best single member's runs are runs of its
    own, one set serving every group and mode of the env, so they pair with no ensemble's. ``margins[env]`` is the
    spec's margin in return units (``margin_source`` "spec"); None: :data:`EQUIVALENCE_FRACTION` of |the best
    single's mean| in that env ("default"). No best single runs in an env: no rows for it.
    """
    best: dict[str, list[float]] = defaultdict(list)
    cells: dict[tuple[str, str, str, str], list[float]] = defaultdict(list)  # env, group, aggregation, mode
    for p in perfs:
        if p.aggregation == BEST_SINGLE:
            best[p.env].append(p.performance)
        else:
            cells[(p.env, p.group, p.aggregation, p.mode)].append(p.performance)
    rows = []
    for (env, group, agg, mode), vals in sorted(cells.items()):
        if env not in best:
            continue
        given = margins.get(env)
        mx, mb = mean_ci(vals), mean_ci(best[env])
        margin = given if given is not None else EQUIVALENCE_FRACTION * abs(mb.mean)
        e = tost_welch(vals, best[env], margin, alpha)
        rows.append(dict(env=env, group=group, aggregation=agg, mode=mode, n=mx.n, mean=mx.mean, n_best=mb.n,
                         mean_best=mb.mean, diff=mx.mean - mb.mean, margin=margin,
                         margin_source="spec" if given is not None else "default", ci90_low=e.ci90_low,
                         ci90_high=e.ci90_high, ci_low=e.ci_low, ci_high=e.ci_high, p_tost=e.p_tost,
                         p_value=e.p_value, verdict=e.verdict))
    return rows


def robust_table(perfs: list[RunPerf], modes: list[str], aggregations: list[str],
                 pool_random: bool = False,
                 mode_labels: Optional[Mapping[str, Sequence[str]]] = None) -> list[dict[str, Any]]:
    """IQM with a stratified-bootstrap CI (strata: env x group) and P(improvement over average).

    ``pool_random``: random ensembles are draws from one distribution, so their strata are the envs (every
    ``random-*`` group of an env pooled, as the ``random`` rows of the final table); per ensemble, a stratum
    would hold one run per aggregation and normalise every score to 0 or 1. ``mode_labels``: the labels each mode
    has runs of (the others get no row there). A stratum is normalised over every run in it, every label's, so
    a study's factor levels also set its baseline's scale."""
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
            if mode_labels is not None and agg not in mode_labels.get(mode, aggregations):
                continue  # a factor level without runs in this mode by design (member_epsilon: online only)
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


def run_rows(data: StudyRecords) -> list[dict[str, Any]]:
    """One row per run in id order: its cell, replicate and seed, state, length (the steps it was to train; a
    pruned run's: the steps it trained), and its performance (the mean of its last ``metric_window`` tests, as
    the summary tables compute it; NaN unless done)."""
    perf = {p.run_id: p.performance for p in run_performances(data.runs, data.points, data.spec.metric_window)}
    return [dict(run_id=r.id, env=r.env, group=r.group, aggregation=r.aggregation, mode=r.mode, replicate=r.replicate,
                 seed=r.seed, status=r.status, performance=perf.get(r.id, math.nan),
                 steps=r.progress_step if r.status == RunStatus.pruned else r.steps_total,
                 compute_seconds=r.compute_seconds, precision=r.precision) for r in sorted(data.runs, key=lambda r: r.id)]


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


SUMMARY_TABLES = ("final", "regret", "regret_groups", "paired", "equivalence", "robust")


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
                out["regret" + suffix] = regret_table(final, modes, regret_aggregations(spec, env_td), perfs)
            if "regret_groups" + suffix in names:
                out["regret_groups" + suffix] = regret_groups_table(final, modes, regret_aggregations(spec, env_td),
                                                                    perfs)
    if "paired" in names:
        out["paired"] = paired_table(perfs, aggs, unit)
    if "paired_groups" in names:
        out["paired_groups"] = paired_groups_table(perfs, aggs)  # [] for random studies: no fixed groups
    if "equivalence" in names:
        out["equivalence"] = equivalence_table(perfs, spec.equivalence_margin)
    if "robust" in names:  # the bootstrap: the costly one
        out["robust"] = robust_table(perfs, modes, aggs, pool_random=unit == "ensemble",
                                     mode_labels={m: spec.mode_labels(m) for m in modes})
    return {k: out[k] for k in names}
