"""Where W puts the credit (Eq. 8's weights of the weighted aggregations): at the end of training, and over it.

- ``credit``: env, group, aggregation, mode, n, members, good, uniform_good, w_good, w_good_ci_low,
  w_good_ci_high, choice_good, min_scale, w_min_scale, w_min_scale_ci_low, w_min_scale_ci_high, choice_min_scale
  (:func:`credit_table`).
- ``credit_curve``: env, group, aggregation, mode, test, step, n, members, good, uniform_good, w_good,
  w_good_ci_low, w_good_ci_high, min_scale, w_min_scale, w_min_scale_ci_low, w_min_scale_ci_high: the same W
  shares at each test of the runs (:func:`credit_curve_table`), so that what W learns can be read against the W
  updates it has had (docs/method.md, "W under Adam").

Pure functions of records (:mod:`wqe.analysis.runs`), as :mod:`wqe.analysis.tables`.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any, Iterator, Mapping, Sequence

from wqe.analysis.runs import PointRecord, StudyRecords
from wqe.analysis.stats import mean_ci
from wqe.measure import performance_window
from wqe.vocab import WEIGHTED_STRATEGIES, RunStatus, strategy_of

CREDIT_COLUMNS = ["env", "group", "aggregation", "mode", "n", "members", "good", "uniform_good", "w_good", "w_good_ci_low",
                  "w_good_ci_high", "choice_good", "min_scale", "w_min_scale", "w_min_scale_ci_low",
                  "w_min_scale_ci_high", "choice_min_scale"]
CREDIT_CURVE_COLUMNS = ["env", "group", "aggregation", "mode", "test", "step", "n", "members", "good", "uniform_good",
                        "w_good", "w_good_ci_low", "w_good_ci_high", "min_scale", "w_min_scale", "w_min_scale_ci_low",
                        "w_min_scale_ci_high"]
CreditKey = tuple[str, str, str, str]  # env, group, aggregation, mode
#: A cell's ensemble shape: members, good members, the smallest reward scale, whether not all share it.
CreditShape = tuple[int, int, float, bool]


def _weighted_runs(data: StudyRecords) -> Iterator[tuple[CreditKey, Sequence[Mapping[str, Any]],
                                                       Sequence[PointRecord]]]:
    """Each done run of a weighted aggregation with members and test points: its cell, members and points."""
    for r in data.runs:
        if r.status != RunStatus.done or strategy_of(r.aggregation) not in WEIGHTED_STRATEGIES:
            continue
        ensemble = data.ensembles.get(r.ensemble_id)
        cfgs, pts = (ensemble.members if ensemble else ()), data.points_of(r.id)
        if cfgs and pts:
            yield (r.env, r.group, r.aggregation, r.mode), cfgs, pts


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
    for key, cfgs, pts in _weighted_runs(data):
        shape[key], credit = _run_credit(cfgs, pts, data.spec.metric_window)
        cells[key].append(credit)
    return [_credit_row(key, vals, shape[key]) for key, vals in sorted(cells.items())]


def _credit_members(cfgs: Sequence[Mapping[str, Any]]) -> tuple[CreditShape, list[int], list[int]]:
    """An ensemble's shape, its good members, and its members with the smallest reward scale."""
    good = [i for i, c in enumerate(cfgs) if c.get("role") == "good"]
    scales = [float(c.get("reward_scale", 1.0)) for c in cfgs]
    smallest = min(scales)
    low = [i for i, sc in enumerate(scales) if sc == smallest]
    return (len(cfgs), len(good), smallest, len(low) < len(cfgs)), good, low


def _run_credit(cfgs: Sequence[Mapping[str, Any]], pts: Sequence[PointRecord],
                window: int) -> tuple[CreditShape, tuple[float, float, float, float]]:
    """One run's ensemble shape, and its final W and window action shares of the good members and of the
    members with the smallest reward scale."""
    shape, good, low = _credit_members(cfgs)
    last = pts[-1].weights
    tail = performance_window(pts, window)  # the tests the run's performance averages
    total = sum(sum(p.choices) for p in tail)

    def chose(idx: list[int]) -> float:
        return sum(p.choices[i] for p in tail for i in idx) / total if total else float("nan")

    return shape, (sum(last[i] for i in good), chose(good), sum(last[i] for i in low), chose(low))


def credit_curve_table(data: StudyRecords) -> list[dict[str, Any]]:
    """:func:`credit_table`'s W shares at every test, per (env, group, aggregation, mode) and test index.

    ``test`` counts a run's tests from 0 (the test before any training); ``step`` is the runs' mean training
    step at that test (the same for every run of a task whose episodes have a fixed length). ``n``: the done
    runs with that test. Means and 95% t-intervals over those runs, as in ``credit``."""
    cells: dict[tuple[CreditKey, int], list[tuple[int, float, float]]] = defaultdict(list)
    shape: dict[CreditKey, CreditShape] = {}
    for key, cfgs, pts in _weighted_runs(data):
        shape[key], good, low = _credit_members(cfgs)
        for k, p in enumerate(pts):
            cells[(key, k)].append((p.step, sum(p.weights[i] for i in good), sum(p.weights[i] for i in low)))
    rows = []
    for (key, k), vals in sorted(cells.items()):
        n_members, n_good, min_scale, distinct = shape[key]
        rows.append(dict(zip(("env", "group", "aggregation", "mode"), key), test=k,
                         step=round(sum(v[0] for v in vals) / len(vals)), n=len(vals), members=n_members,
                         good=n_good, uniform_good=n_good / n_members,
                         **_share("w_good", [v[1] for v in vals], n_good > 0), min_scale=min_scale,
                         **_share("w_min_scale", [v[2] for v in vals], distinct)))
    return rows


def _share(name: str, values: list[float], defined: bool) -> dict[str, float]:
    """``name``, ``name_ci_low``, ``name_ci_high``: the runs' mean W share with its 95% t-interval, NaN where the
    share is undefined (no good member; every member at the smallest reward scale)."""
    ci = mean_ci(values)
    nan = float("nan")
    return {name: ci.mean if defined else nan, f"{name}_ci_low": ci.ci_low if defined else nan,
            f"{name}_ci_high": ci.ci_high if defined else nan}


def _credit_row(key: CreditKey, vals: list[tuple[float, float, float, float]], shape: CreditShape) -> dict[str, Any]:
    """A credit row: means and 95% t-intervals over the cell's runs (NaN where the share is undefined)."""
    n_members, n_good, min_scale, distinct = shape
    nan = float("nan")
    return dict(zip(("env", "group", "aggregation", "mode"), key), n=len(vals), members=n_members,
                good=n_good, uniform_good=n_good / n_members, **_share("w_good", [v[0] for v in vals], n_good > 0),
                choice_good=sum(v[1] for v in vals) / len(vals) if n_good else nan, min_scale=min_scale,
                **_share("w_min_scale", [v[2] for v in vals], distinct),
                choice_min_scale=sum(v[3] for v in vals) / len(vals) if distinct else nan)
