"""Study tables computed from the stored curves: final performance, regret (Table 2), pairs, robust aggregates.

Column names are stable (they are the CSV exports' headers):
- ``final``: env, group, aggregation, mode, n, mean, ci_low, ci_high (95% t-interval over runs). The
  best-single baseline has aggregation ``best_single``; its one set of runs is listed under every mode of
  the study, since a single member acts the same in both modes. Random-ensemble studies add rows with group
  ``random``: every run of every random ensemble pooled (the paper's Swimmer numbers).
- ``regret``: mode, then one column per aggregation (Eq. 11 summed over envs and groups), one row per mode.
- ``paired``: env, mode, a, b, n, mean_diff, ci_low, ci_high: per-ensemble differences a - b, for studies
  where several aggregations ran on the same ensembles and seeds.
- ``robust``: mode, aggregation, n, iqm, iqm_ci_low, iqm_ci_high, p_improve_vs_average.
- ``curves``: run_id, env, group, aggregation, mode, seed, kind (test|train), episode, step, return.
- ``weights``: run_id, env, group, aggregation, mode, seed, step, member, weight, choices, mean_abs_td.
A run's performance is the mean return of its last ``metric_window`` tests after step 0, recomputed here.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from dataclasses import dataclass
from typing import IO, Any, Iterator

from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.analysis.stats import (mean_ci, paired_difference, probability_of_improvement, relative_regret,
                                stratified_bootstrap_ci)
from wqe.rl.trainer import performance
from wqe.store.models import EpisodeReturn, Run, Study, TestPoint
from wqe.study.spec import BEST_SINGLE

FINAL_COLUMNS = ["env", "group", "aggregation", "mode", "n", "mean", "ci_low", "ci_high"]
PAIRED_COLUMNS = ["env", "mode", "a", "b", "n", "mean_diff", "ci_low", "ci_high"]
ROBUST_COLUMNS = ["mode", "aggregation", "n", "iqm", "iqm_ci_low", "iqm_ci_high", "p_improve_vs_average"]
CURVE_COLUMNS = ["run_id", "env", "group", "aggregation", "mode", "seed", "kind", "episode", "step", "return"]
RANDOM_POOL = "random"  # the group name of the pooled random-ensemble rows
WEIGHT_COLUMNS = ["run_id", "env", "group", "aggregation", "mode", "seed", "step", "member", "weight", "choices",
                  "mean_abs_td"]


@dataclass
class RunPerf:
    """One finished run and its recomputed final performance."""

    run_id: int
    env: str
    group: str
    aggregation: str
    mode: str
    seed: int
    replicate: int
    performance: float


def run_performances(session: Session, study: Study) -> list[RunPerf]:
    """Every done run of the study with its performance recomputed from its stored test points."""
    window = int(study.spec.get("metric_window", 20))
    runs = session.scalars(select(Run).where(Run.study_id == study.id, Run.status == "done").order_by(Run.id)).all()
    points: dict[int, list[TestPoint]] = defaultdict(list)
    for tp in session.scalars(select(TestPoint).join(Run, Run.id == TestPoint.run_id).where(
            Run.study_id == study.id, Run.status == "done").order_by(TestPoint.run_id, TestPoint.idx)):
        points[tp.run_id].append(tp)
    return [RunPerf(r.id, r.env, r.group_name, r.aggregation, r.mode, r.seed, r.replicate,
                    performance(points[r.id], window)) for r in runs]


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


def regret_table(final: list[dict[str, Any]], modes: list[str], aggregations: list[str]) -> list[dict[str, Any]]:
    """Table 2: average relative regret per training mode and aggregation (best-single excluded)."""
    rows = []
    for mode in modes:
        perf: dict[tuple[str, str], dict[str, float]] = defaultdict(dict)
        for r in final:
            if r["mode"] == mode and r["aggregation"] != BEST_SINGLE and r["group"] != RANDOM_POOL:
                perf[(r["env"], r["group"])][r["aggregation"]] = r["mean"]
        reg = relative_regret(perf)
        rows.append({"mode": mode, **{a: reg.get(a, float("nan")) for a in aggregations}})
    return rows


def paired_table(perfs: list[RunPerf], aggregations: list[str]) -> list[dict[str, Any]]:
    """Per env and mode, for each pair of aggregations: the mean paired difference over matched runs."""
    by: dict[tuple[str, str, str], dict[tuple[str, int], float]] = defaultdict(dict)
    for p in perfs:
        by[(p.env, p.mode, p.aggregation)][(p.group, p.replicate)] = p.performance
    rows = []
    envs_modes = sorted({(p.env, p.mode) for p in perfs if p.aggregation != BEST_SINGLE})
    for env, mode in envs_modes:
        for i, a in enumerate(aggregations):
            for b in aggregations[i + 1:]:
                xa, xb = by.get((env, mode, a), {}), by.get((env, mode, b), {})
                keys = sorted(set(xa) & set(xb))
                if not keys:
                    continue
                est = paired_difference([xa[k] for k in keys], [xb[k] for k in keys])
                rows.append(dict(env=env, mode=mode, a=a, b=b, n=est.n, mean_diff=est.mean, ci_low=est.ci_low,
                                 ci_high=est.ci_high))
    return rows


def robust_table(perfs: list[RunPerf], modes: list[str], aggregations: list[str]) -> list[dict[str, Any]]:
    """IQM with a stratified-bootstrap CI (strata: env x group) and P(improvement over average)."""
    rows = []
    for mode in modes:
        strata_keys = sorted({(p.env, p.group) for p in perfs if p.mode == mode and p.aggregation != BEST_SINGLE})

        def strata(agg: str) -> list[list[float]]:
            # Scores are normalised per stratum to [0, 1] by the min and max over every run in it, as rliable
            # normalises per task, so envs with different reward scales mix fairly.
            out = []
            for key in strata_keys:
                allv = [p.performance for p in perfs if p.mode == mode and (p.env, p.group) == key]
                lo, hi = min(allv), max(allv)
                vals = [p.performance for p in perfs if p.mode == mode and p.aggregation == agg
                        and (p.env, p.group) == key]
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


def _runs(session: Session, study: Study) -> dict[int, Run]:
    return {r.id: r for r in session.scalars(select(Run).where(Run.study_id == study.id))}


def curve_rows(session: Session, study: Study) -> Iterator[dict[str, Any]]:
    """Long-format learning curves: every test point and every training episode of every run."""
    runs = _runs(session, study)
    ids = list(runs)

    def meta(r: Run) -> dict[str, Any]:
        return dict(run_id=r.id, env=r.env, group=r.group_name, aggregation=r.aggregation, mode=r.mode, seed=r.seed)

    for tp in session.scalars(select(TestPoint).where(TestPoint.run_id.in_(ids)).order_by(TestPoint.run_id, TestPoint.idx)):
        yield {**meta(runs[tp.run_id]), "kind": "test", "episode": tp.episode, "step": tp.step, "return": tp.ret}
    for er in session.scalars(select(EpisodeReturn).where(EpisodeReturn.run_id.in_(ids)).order_by(
            EpisodeReturn.run_id, EpisodeReturn.episode)):
        yield {**meta(runs[er.run_id]), "kind": "train", "episode": er.episode, "step": er.step, "return": er.ret}


def weight_rows(session: Session, study: Study) -> Iterator[dict[str, Any]]:
    """Long-format W traces, action-choice counts and mean |TD| per member at every test point."""
    runs = _runs(session, study)
    for tp in session.scalars(select(TestPoint).where(TestPoint.run_id.in_(list(runs))).order_by(
            TestPoint.run_id, TestPoint.idx)):
        r = runs[tp.run_id]
        for i, w in enumerate(tp.weights):
            yield dict(run_id=r.id, env=r.env, group=r.group_name, aggregation=r.aggregation, mode=r.mode,
                       seed=r.seed, step=tp.step, member=i, weight=w, choices=tp.choices[i],
                       mean_abs_td=tp.mean_abs_td[i])


def pooled_random_rows(perfs: list[RunPerf], modes: list[str]) -> list[dict[str, Any]]:
    """Per env, aggregation and mode: mean and CI over all random ensembles (group ``random``)."""
    pooled = [RunPerf(p.run_id, p.env, RANDOM_POOL, p.aggregation, p.mode, p.seed, p.replicate, p.performance)
              for p in perfs if p.group.startswith("random-")]
    return final_table(pooled, modes)


SUMMARY_TABLES = ("final", "regret", "paired", "robust")


def study_tables(session: Session, study: Study,
                 names: tuple[str, ...] = SUMMARY_TABLES) -> dict[str, list[dict[str, Any]]]:
    """The named summary tables of a study (all four by default); only those asked for are computed."""
    modes = list(study.spec["modes"])
    aggs = list(study.spec["aggregations"])
    perfs = run_performances(session, study)
    out: dict[str, list[dict[str, Any]]] = {}
    if "final" in names or "regret" in names:
        final = final_table(perfs, modes)
        if study.spec["members"]["source"] == "random":
            final = final + pooled_random_rows(perfs, modes)
        out["final"] = final
        if "regret" in names:
            out["regret"] = regret_table(final, modes, aggs)
    if "paired" in names:
        out["paired"] = paired_table(perfs, aggs)
    if "robust" in names:  # the bootstrap: the costly one
        out["robust"] = robust_table(perfs, modes, aggs)
    return {k: out[k] for k in names}


EXPORTS = ("regret", "final", "paired", "robust", "curves", "weights")


def export_table(session: Session, study: Study, table: str) -> tuple[list[str], list[dict[str, Any]]]:
    """Columns and rows of one exportable table (the CSV exports and the dashboard's downloads)."""
    if table == "curves":
        return CURVE_COLUMNS, list(curve_rows(session, study))
    if table == "weights":
        return WEIGHT_COLUMNS, list(weight_rows(session, study))
    if table not in EXPORTS:
        raise KeyError(f"unknown table {table!r}: choose one of {', '.join(EXPORTS)}")
    columns = {"final": FINAL_COLUMNS, "paired": PAIRED_COLUMNS, "robust": ROBUST_COLUMNS,
               "regret": ["mode", *study.spec["aggregations"]]}[table]
    return columns, study_tables(session, study, (table,))[table]


def write_csv(fh: IO[str], columns: list[str], rows: list[dict[str, Any]]) -> None:
    """Rows as CSV with a header; non-finite numbers become empty cells."""
    w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()})
