"""The analysis layer on tiny hand-made inputs, against numbers worked out by hand (the arithmetic is in the
comments; t quantiles from a table: t(0.975, 2) = 4.302653, t(0.975, 8) = 2.306004)."""

import math
from types import SimpleNamespace

import pytest

from wqe.analysis.series import downsample, mean_curve, weight_trace
from wqe.analysis.stats import cell_regret, relative_regret
from wqe.analysis.tables import (RunPerf, paired_comparison, paired_table, regret_groups_table, regret_table)

T975_2, T975_8 = 4.302653, 2.306004

# Three random ensembles x 3 replicates, two aggregations, one env and mode (the runs = 3 case).
#                a (softmax_tderror)   b (average)
# random-0:      10 12 14  mean 12     9 10 11  mean 10   diff 2
# random-1:      20 22 24  mean 22    17 18 19  mean 18   diff 4
# random-2:      30 30 30  mean 30    30 30 30  mean 30   diff 0
A = {"random-0": [10.0, 12.0, 14.0], "random-1": [20.0, 22.0, 24.0], "random-2": [30.0, 30.0, 30.0]}
B = {"random-0": [9.0, 10.0, 11.0], "random-1": [17.0, 18.0, 19.0], "random-2": [30.0, 30.0, 30.0]}


def perfs(a=A, b=B, env="swimmer", mode="online"):
    out = []
    for agg, table in (("softmax_tderror", a), ("average", b)):
        for group, vals in table.items():
            for r, v in enumerate(vals):
                out.append(RunPerf(len(out), env, group, agg, mode, 1000 + r, r, v))
    return out


def test_paired_by_ensemble_averages_replicates_first():
    c = paired_comparison(perfs(), "swimmer", "online", "softmax_tderror", "average", unit="ensemble")
    assert c.unit == "ensemble" and [(p.group, p.replicate, p.runs) for p in c.points] == [
        ("random-0", None, 3), ("random-1", None, 3), ("random-2", None, 3)]
    assert [(p.a, p.b) for p in c.points] == [(12.0, 10.0), (22.0, 18.0), (30.0, 30.0)]
    # d = [2, 4, 0]: mean 2, sd sqrt((0 + 4 + 4) / 2) = 2, se 2 / sqrt(3) = 1.154701, half 4.968276
    assert c.diff.n == 3 and c.diff.mean == pytest.approx(2.0)
    half = T975_2 * 2 / math.sqrt(3)
    assert (c.diff.ci_low, c.diff.ci_high) == pytest.approx((2 - half, 2 + half))
    assert (c.diff.ci_low, c.diff.ci_high) == pytest.approx((-2.968276, 6.968276), abs=1e-5)
    # a = [12, 22, 30]: mean 64/3, squares (28/3)^2 + (2/3)^2 + (26/3)^2 = 1464/9, var 732/9, sd 9.018500
    assert c.est_a.mean == pytest.approx(64 / 3)
    assert c.est_a.ci_high - c.est_a.mean == pytest.approx(T975_2 * 9.018500 / math.sqrt(3), abs=1e-4)
    # b = [10, 18, 30]: mean 58/3; the paired difference is the difference of the two means
    assert c.est_b.mean == pytest.approx(58 / 3) and c.diff.mean == pytest.approx(c.est_a.mean - c.est_b.mean)
    # Random ensembles (random-*) pair by ensemble by default.
    assert paired_comparison(perfs(), "swimmer", "online", "softmax_tderror", "average").unit == "ensemble"


def test_paired_by_run_matches_ensemble_and_seed():
    c = paired_comparison(perfs(), "swimmer", "online", "softmax_tderror", "average", unit="run")
    # d = [1 2 3 | 3 4 5 | 0 0 0]: mean 18/9 = 2; squares 1 0 1 1 4 9 4 4 4 = 28, var 28/8 = 3.5
    assert c.unit == "run" and c.diff.n == 9 and c.diff.mean == pytest.approx(2.0)
    half = T975_8 * math.sqrt(3.5) / 3
    assert (c.diff.ci_low, c.diff.ci_high) == pytest.approx((2 - half, 2 + half))
    assert (c.diff.ci_low, c.diff.ci_high) == pytest.approx((0.561953, 3.438047), abs=1e-5)
    assert [(p.group, p.replicate) for p in c.points][:2] == [("random-0", 0), ("random-0", 1)]
    # The run unit calls the difference significant; by ensemble (the sample's real size, 3) it is not.
    assert c.diff.ci_low > 0 > paired_comparison(perfs(), "swimmer", "online", "softmax_tderror", "average",
                                                 unit="ensemble").diff.ci_low


def test_pairs_only_matched_replicates():
    # random-1's replicate 2 has not finished under average: that ensemble pairs replicates 0 and 1 only.
    b = {**B, "random-1": [17.0, 18.0]}
    c = paired_comparison(perfs(b=b), "swimmer", "online", "softmax_tderror", "average", unit="ensemble")
    p1 = c.points[1]
    assert (p1.group, p1.runs, p1.a, p1.b) == ("random-1", 2, 21.0, 17.5)  # (20 + 22) / 2, (17 + 18) / 2
    assert c.diff.mean == pytest.approx((2 + 3.5 + 0) / 3)
    # A NaN performance (a run with no test) is not a run; other envs and modes are not mixed in.
    nan = perfs(a={**A, "random-2": [float("nan")] * 3}) + perfs(env="hopper")
    c = paired_comparison(nan, "swimmer", "online", "softmax_tderror", "average", unit="ensemble")
    assert [p.group for p in c.points] == ["random-0", "random-1"] and c.diff.mean == pytest.approx(3.0)
    empty = paired_comparison(perfs(), "swimmer", "alternate", "softmax_tderror", "average")
    assert empty.points == [] and empty.diff.n == 0 and math.isnan(empty.diff.mean)


def test_paired_table_rows_are_paired_comparison():
    for unit, n in (("ensemble", 3), ("run", 9)):
        (row,) = paired_table(perfs(), ["softmax_tderror", "average"], unit)
        c = paired_comparison(perfs(), "swimmer", "online", "softmax_tderror", "average", unit)
        assert row == dict(env="swimmer", mode="online", a="softmax_tderror", b="average", unit=unit, n=n,
                           mean_a=c.est_a.mean, mean_b=c.est_b.mean, mean_diff=c.diff.mean, ci_low=c.diff.ci_low,
                           ci_high=c.diff.ci_high, sd_diff=c.sd_diff, p_value=c.p_value, p_holm=c.p_value)


def final_rows(cells):
    return [dict(env=e, group=g, aggregation=a, mode=m, n=2, mean=v, ci_low=v - 1, ci_high=v + 1)
            for (e, g, m), by in cells.items() for a, v in by.items()]


FINAL = final_rows({
    # pendulum g1: range 3 - 1 = 2 -> average (3 - 1) / 2 = 1, softmax_tderror 0, tderror (3 - 2.5) / 2 = 0.25
    ("pendulum", "g1", "online"): {"average": 1.0, "softmax_tderror": 3.0, "tderror": 2.5},
    # pendulum g2: all tie -> 0 for everyone
    ("pendulum", "g2", "online"): {"average": 10.0, "softmax_tderror": 10.0, "tderror": 10.0},
    # cartpole g1: range 4 -> average 1, softmax_tderror 0, tderror (4 - 2) / 4 = 0.5
    ("cartpole", "g1", "online"): {"average": 0.0, "softmax_tderror": 4.0, "tderror": 2.0},
    # alternate: tderror not finished anywhere -> no complete cell
    ("pendulum", "g1", "alternate"): {"average": 5.0, "softmax_tderror": 4.0},
    # the baseline and the random pool are not groups of Eq. 11
    ("pendulum", "best_single", "online"): {"best_single": 100.0},
    ("pendulum", "random", "online"): {"average": -50.0, "softmax_tderror": 50.0, "tderror": 0.0},
})
AGGS = ["average", "softmax_tderror", "tderror"]


def test_regret_groups_hand_computed():
    rows = regret_groups_table(FINAL, ["online", "alternate"], AGGS)
    assert [(r["env"], r["group"], r["mode"]) for r in rows] == [
        ("cartpole", "g1", "online"), ("pendulum", "g1", "online"), ("pendulum", "g1", "alternate"),
        ("pendulum", "g2", "online")]
    by = {(r["env"], r["group"], r["mode"]): r for r in rows}
    assert {a: by[("pendulum", "g1", "online")][a] for a in AGGS} == pytest.approx(
        {"average": 1.0, "softmax_tderror": 0.0, "tderror": 0.25})
    assert {a: by[("pendulum", "g2", "online")][a] for a in AGGS} == {"average": 0.0, "softmax_tderror": 0.0,
                                                                      "tderror": 0.0}
    assert {a: by[("cartpole", "g1", "online")][a] for a in AGGS} == pytest.approx(
        {"average": 1.0, "softmax_tderror": 0.0, "tderror": 0.5})
    assert all(math.isnan(by[("pendulum", "g1", "alternate")][a]) for a in AGGS)  # tderror missing: unknown


def test_regret_table_is_the_sum_of_regret_groups():
    online, alternate = regret_table(FINAL, ["online", "alternate"], AGGS)
    assert online == pytest.approx({"mode": "online", "average": 2.0, "softmax_tderror": 0.0, "tderror": 0.75})
    # alternate: no cell has all three aggregations yet -> unknown, not a regret of 0
    assert alternate["mode"] == "alternate" and all(math.isnan(alternate[a]) for a in AGGS)
    groups = regret_groups_table(FINAL, ["online", "alternate"], AGGS)
    for a in AGGS:
        assert online[a] == pytest.approx(sum(r[a] for r in groups if r["mode"] == "online"))


def test_cell_regret_and_relative_regret():
    perf = {("e", "g"): {"a": 1.0, "b": 3.0}, ("e", "h"): {"a": 2.0}}
    assert cell_regret(perf) == {("e", "g"): {"a": 1.0, "b": 0.0}, ("e", "h"): pytest.approx(
        {"a": float("nan"), "b": float("nan")}, nan_ok=True)}
    assert relative_regret(perf) == {"a": 1.0, "b": 0.0}  # the incomplete cell is skipped for both
    assert all(math.isnan(v) for v in relative_regret({("e", "h"): {"a": 2.0}}, ["a", "b"]).values())


def tp(idx, step, ret, weights=(), choices=()):
    return SimpleNamespace(idx=idx, step=step, ret=ret, weights=list(weights), choices=list(choices))


def test_mean_curve_hand_computed():
    pts = {1: [tp(0, 0, 1.0), tp(1, 100, 4.0)], 2: [tp(0, 0, 2.0), tp(1, 100, 6.0)],
           3: [tp(0, 0, 3.0), tp(1, 100, 8.0)], 4: [tp(0, 0, 2.0)]}  # run 4 is still training: at test 0 only
    c = mean_curve(pts, 400)
    assert c.runs == 4 and c.step == [0, 100]
    # test 0: [1, 2, 3, 2]: mean 2, sd sqrt(2/3), se sqrt(2/3)/2; t(0.975, 3) = 3.182446
    e0, e1 = c.estimates
    assert e0.n == 4 and e0.mean == 2.0 and e0.ci_high - 2.0 == pytest.approx(3.182446 * math.sqrt(2 / 3) / 2, abs=1e-5)
    # test 1: [4, 6, 8]: mean 6, sd 2, se 1.154701, half 4.968276
    assert e1.n == 3 and e1.mean == 6.0 and (e1.ci_low, e1.ci_high) == pytest.approx((1.031724, 10.968276), abs=1e-5)
    assert mean_curve({}, 400).runs == 0 and mean_curve({}, 400).step == []


def test_weight_trace_hand_computed():
    pts = {1: [tp(0, 50, 0.0, [0.2, 0.8], [1, 3])], 2: [tp(0, 50, 0.0, [0.4, 0.6], [2, 2])],
           3: [tp(0, 50, 0.0, [None, None], [0, 0])]}  # no W (an unweighted aggregation), no action chosen
    w = weight_trace(pts, 2, 400)
    assert w.runs == 3 and w.step == [50]
    assert [m[0] for m in w.weights] == pytest.approx([0.3, 0.7])  # runs without a W are left out
    # fractions: run 1 [1/4, 3/4], run 2 [1/2, 1/2], run 3 [0, 0] -> means [0.25, 0.4166667]
    assert [m[0] for m in w.choice_fraction] == pytest.approx([0.25, 1.25 / 3])


def test_downsample_keeps_ends():
    assert downsample(5, 2) == [0, 4] and downsample(3, 400) == [0, 1, 2]
    assert downsample(101, 11) == list(range(0, 101, 10))
