"""Analysis statistics on small hand-computed tables."""

import math

import numpy as np
import pytest

from wqe.analysis.stats import (iqm, mean_ci, paired_difference, probability_of_improvement, relative_regret,
                                stratified_bootstrap_ci)
from wqe.analysis.tables import RunPerf, final_table, paired_table, regret_table


def test_mean_ci_hand_computed():
    # mean 3, sd sqrt(2.5) = 1.58114, se 0.70711, t(0.975, 4) = 2.77645 -> half width 1.96324
    est = mean_ci([1, 2, 3, 4, 5])
    assert est.n == 5 and est.mean == 3
    assert est.ci_low == pytest.approx(1.03676, abs=1e-4) and est.ci_high == pytest.approx(4.96324, abs=1e-4)
    one = mean_ci([7.0])
    assert one.mean == 7.0 and math.isnan(one.ci_low)
    assert mean_ci([1.0, float("nan"), 3.0]).n == 2  # NaN (a failed metric) is not a run


def test_relative_regret_hand_computed():
    perf = {
        ("pendulum", "g1"): {"average": -100.0, "softmax_tderror": -50.0, "tderror": -80.0},  # range 50
        ("pendulum", "g2"): {"average": 10.0, "softmax_tderror": 10.0, "tderror": 10.0},  # a tie: adds 0
        ("cartpole", "g1"): {"average": 0.0, "softmax_tderror": 4.0, "tderror": 2.0},  # range 4
    }
    r = relative_regret(perf)
    assert r == pytest.approx({"average": 1.0 + 0 + 1.0, "softmax_tderror": 0.0, "tderror": 0.6 + 0 + 0.5})


def test_relative_regret_is_invariant_to_reward_affine_maps():
    perf = {("e", "g"): {"a": 1.0, "b": 3.0, "c": 2.5}}
    scaled = {k: {a: 7 * v - 100 for a, v in cell.items()} for k, cell in perf.items()}
    assert relative_regret(perf) == pytest.approx(relative_regret(scaled))


def test_paired_difference_hand_computed():
    # d = [2, 1, 3]: mean 2, sd 1, se 0.57735, t(0.975, 2) = 4.30265 -> half width 2.48414
    est = paired_difference([3, 5, 7], [1, 4, 4])
    assert est.mean == 2 and est.ci_low == pytest.approx(-0.48414, abs=1e-4)
    assert est.ci_high == pytest.approx(4.48414, abs=1e-4)
    # Pairing removes the shared ensemble effect: the unpaired intervals overlap, the paired one does not.
    a, b = [10.0, 20.0, 30.0, 40.0], [9.0, 19.2, 28.9, 39.1]
    assert mean_ci(a).ci_low < mean_ci(b).ci_high and paired_difference(a, b).ci_low > 0
    with pytest.raises(ValueError):
        paired_difference([1, 2], [1])


def test_iqm_and_probability_of_improvement():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5  # mean of the middle four
    assert iqm([0, 0, 0, 100]) == 0.0  # an outlier run does not move it
    assert probability_of_improvement([[1, 3]], [[2, 2]]) == 0.5
    assert probability_of_improvement([[2]], [[2]]) == 0.5  # ties count half
    assert probability_of_improvement([[1, 3], [3, 4]], [[2, 2], [1, 2]]) == 0.75  # averaged over tasks


def test_stratified_bootstrap_resamples_within_strata():
    # Resampling within each stratum keeps 3 runs of each: every resample's mean is exactly 5.
    est = stratified_bootstrap_ci([[0, 0, 0], [10, 10, 10]], statistic=np.mean, reps=200)
    assert est.mean == est.ci_low == est.ci_high == 5.0 and est.n == 6
    est = stratified_bootstrap_ci([[0, 1, 2, 3, 4, 5, 6, 7]], statistic=np.mean, reps=2000, seed=1)
    assert est.ci_low < 3.5 < est.ci_high and est.ci_high - est.ci_low < 4


def runs(table):
    out, i = [], 0
    for (env, group, agg, mode), vals in table.items():
        for r, v in enumerate(vals):
            out.append(RunPerf(i, env, group, agg, mode, r, r, v))
            i += 1
    return out


def test_final_regret_and_paired_tables():
    perfs = runs({("p", "g", "average", "online"): [1.0, 2.0, 3.0],
                  ("p", "g", "softmax_tderror", "online"): [2.0, 4.0, 3.0],
                  ("p", "best_single", "best_single", "online"): [5.0, 5.0]})
    final = final_table(perfs, ["online", "alternate"])
    by = {(r["aggregation"], r["mode"]): r for r in final}
    assert by[("average", "online")]["mean"] == 2.0 and by[("softmax_tderror", "online")]["mean"] == 3.0
    assert by[("best_single", "alternate")]["mean"] == by[("best_single", "online")]["mean"] == 5.0
    reg = regret_table(final, ["online"], ["average", "softmax_tderror"])
    assert reg == [{"mode": "online", "average": 1.0, "softmax_tderror": 0.0}]
    (pair,) = paired_table(perfs, ["average", "softmax_tderror"])
    # per-seed differences [-1, -2, 0]: mean -1
    assert pair["a"] == "average" and pair["n"] == 3 and pair["mean_diff"] == pytest.approx(-1.0)
