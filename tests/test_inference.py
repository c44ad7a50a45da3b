"""The statistics every study gets, each against scipy, hand-worked numbers or a slow reference.

Paired tables: the paired t-test's p-value (scipy's ttest_rel) and Holm's adjustment over the table. The
equivalence table: TOST against the best single member (scipy's Welch ttest_ind, shifted by the margin). Regret:
the bootstrap interval and p_lowest (a slow loop over replicates). The power plan: the noncentral t power against
a numerical integral over its definition and the normal approximation.
"""

import math

import numpy as np
import pytest
from scipy import integrate
from scipy import stats as sps

from wqe.analysis.power import check_targets, detectable_effect, paired_t_power, pairs_needed, plan_rows
from wqe.analysis.regret import REGRET_REPS, cell_rng, regret_bootstrap, regret_groups_table, regret_table
from wqe.analysis.runs import RunPerf
from wqe.analysis.stats import cell_regret, holm, iqm, lowest_share, t_test_p, tost_welch
from wqe.analysis.tables import (EQUIVALENCE_FRACTION, equivalence_table, final_table, paired_comparison,
                                 paired_groups_table, paired_table)


def perfs_of(cells, mode="online"):
    """RunPerfs from ``{(env, group, aggregation): [performance per replicate]}`` (replicate r: seed 1000 + r)."""
    out = []
    for (env, group, agg), vals in cells.items():
        for r, v in enumerate(vals):
            out.append(RunPerf(len(out), env, group, agg, mode, 1000 + r, r, float(v)))
    return out


# ----------------------------------------------------------------------------------------- paired p-values


def test_paired_p_value_is_scipys_paired_t_test_and_the_intervals_test():
    rng = np.random.default_rng(3)
    for n in (2, 3, 10, 31):
        a = rng.normal(5, 2, n)
        b = a + rng.normal(0.4, 1, n)
        c = paired_comparison(perfs_of({("e", "g", "x"): a, ("e", "g", "y"): b}), "e", "online", "x", "y", "run")
        assert c.p_value == pytest.approx(sps.ttest_rel(a, b).pvalue, rel=1e-10)
        assert c.sd_diff == pytest.approx(np.std(a - b, ddof=1), rel=1e-12)
        assert (c.p_value < 0.05) == (c.diff.ci_low > 0 or c.diff.ci_high < 0)  # the interval's own test
    # A done run without a test point has a NaN performance: n, the interval, p and sd_diff all leave it out.
    a[0] = float("nan")
    c = paired_comparison(perfs_of({("e", "g", "x"): a, ("e", "g", "y"): b}), "e", "online", "x", "y", "run")
    assert c.diff.n == n - 1 and c.p_value == pytest.approx(sps.ttest_rel(a[1:], b[1:]).pvalue, rel=1e-10)
    assert c.sd_diff == pytest.approx(np.std(a[1:] - b[1:], ddof=1), rel=1e-12)
    # no spread: a difference that is always the same is certain; always 0, or one pair: no test
    assert t_test_p([-4.0, -4.0]) == 0.0 and math.isnan(t_test_p([0.0, 0.0])) and math.isnan(t_test_p([1.0]))


def holm_reference(p):
    """Holm's adjusted p-values in the usual vectorised form (statsmodels' multipletests 'holm')."""
    p = np.asarray(p, dtype=float)
    order = np.argsort(p, kind="stable")
    adj = np.maximum.accumulate(np.minimum(1.0, (len(p) - np.arange(len(p))) * p[order]))
    out = np.empty_like(adj)
    out[order] = adj
    return out


def test_holm_hand_computed():
    # sorted 0.01, 0.03, 0.04: 3 x 0.01 = 0.03; 2 x 0.03 = 0.06; 1 x 0.04 = 0.04, raised to the running 0.06
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.6]) == [1.0, 1.0]  # 2 x 0.5 capped at 1; 0.6 raised to 1
    # NaN is no test: the family has 2 members, 2 x 0.01 = 0.02 and max(0.02, 0.02)
    out = holm([0.02, float("nan"), 0.01])
    assert out[0] == pytest.approx(0.02) and math.isnan(out[1]) and out[2] == pytest.approx(0.02)
    assert holm([]) == []


def test_holm_rejects_what_the_step_down_procedure_rejects():
    rng = np.random.default_rng(7)
    for _ in range(200):
        m = int(rng.integers(1, 9))
        p = rng.uniform(0, 0.2, m) ** 2
        adj = holm(p)
        assert adj == pytest.approx(list(holm_reference(p)), rel=1e-12)
        for alpha in (0.01, 0.05, 0.1):
            rejected = set()
            for k, i in enumerate(np.argsort(p, kind="stable")):  # Holm 1979: stop at the first that fails
                if p[i] > alpha / (m - k):
                    break
                rejected.add(int(i))
            assert {i for i, q in enumerate(adj) if q <= alpha} == rejected


def test_holm_against_statsmodels():
    multitest = pytest.importorskip("statsmodels.stats.multitest")
    p = [0.01, 0.04, 0.03, 0.2, 0.001]
    assert holm(p) == pytest.approx(list(multitest.multipletests(p, method="holm")[1]))


def test_one_holm_family_per_table():
    rng = np.random.default_rng(11)
    cells = {(e, g, a): rng.normal(mu, 1.0, 6) for e in ("p", "c") for g in ("g1", "g2")
             for a, mu in (("average", 0.0), ("tderror", 0.6), ("softmax_tderror", 1.2))}
    perfs = perfs_of(cells) + perfs_of(cells, mode="alternate")
    aggs = ["average", "tderror", "softmax_tderror"]
    for rows in (paired_table(perfs, aggs), paired_groups_table(perfs, aggs)):
        # 2 envs x 2 modes x 3 pairs (x 2 groups): every row in the one family
        assert len(rows) in (12, 24)
        assert [r["p_holm"] for r in rows] == pytest.approx(list(holm_reference([r["p_value"] for r in rows])))
        assert all(r["p_holm"] >= r["p_value"] for r in rows)


# ------------------------------------------------------------------------------------------- equivalence


def test_tost_is_two_one_sided_welch_tests():
    rng = np.random.default_rng(5)
    for nx, ny, shift, sx, sy, margin in ((10, 10, 0.1, 1, 1, 1.0), (5, 12, 2.0, 0.5, 3, 1.5),
                                          (30, 30, -0.3, 1, 1, 0.8), (3, 4, 0.0, 1, 2, 5.0)):
        x, y = rng.normal(shift, sx, nx), rng.normal(0, sy, ny)
        e = tost_welch(x, y, margin)
        # H0 d <= -margin is mean(x) <= mean(y - margin); H0 d >= margin is mean(x) >= mean(y + margin)
        lower = sps.ttest_ind(x, y - margin, equal_var=False, alternative="greater").pvalue
        upper = sps.ttest_ind(x, y + margin, equal_var=False, alternative="less").pvalue
        two = sps.ttest_ind(x, y, equal_var=False)
        assert e.p_tost == pytest.approx(max(lower, upper), rel=1e-9)
        assert e.p_value == pytest.approx(two.pvalue, rel=1e-9)
        assert (e.ci90_low, e.ci90_high) == pytest.approx(tuple(two.confidence_interval(0.90)), rel=1e-9)
        assert (e.ci_low, e.ci_high) == pytest.approx(tuple(two.confidence_interval(0.95)), rel=1e-9)
        # TOST at 0.05 rejects exactly when the 90% interval lies inside the margin
        assert (e.verdict == "equivalent") == (-margin < e.ci90_low and e.ci90_high < margin)


def test_tost_verdicts_hand_built():
    base = [10.0, 10.2, 9.8, 10.1, 9.9]
    near = [v + 0.3 for v in base]  # d = 0.3 with a tiny spread: different from 0, and inside a margin of 1
    assert tost_welch(near, base, 1.0).p_value < 0.05 and tost_welch(near, base, 1.0).verdict == "equivalent"
    assert tost_welch(base, base, 1.0).verdict == "equivalent"
    assert tost_welch([v + 5 for v in base], base, 1.0).verdict == "better"
    assert tost_welch([v - 5 for v in base], base, 1.0).verdict == "worse"
    # d = 1 with the 95% interval about [0.5, 1.5]: not equivalent at margin 1, but above 0: better
    e = tost_welch([v + 1 for v in base], base, 1.0)
    assert e.ci_low > 0 and e.ci90_high > 1 and e.verdict == "better"
    # An interval that includes 0 but reaches past the margin is no equivalence: inconclusive
    wide = tost_welch([0.0, 20.0, 5.0, 15.0], [9.0, 11.0, 10.0, 10.0], 1.0)
    assert wide.ci_low < 0 < wide.ci_high and wide.verdict == "inconclusive"
    # No spread on either side: the difference is known; one run: nothing is
    assert tost_welch([3.0, 3.0], [1.0, 1.0], 5.0).verdict == "equivalent"
    assert tost_welch([3.0, 3.0], [1.0, 1.0], 1.0).verdict == "better"
    # ... and a difference known to be exactly the margin is not within it (0/0 on that side: no rejection)
    assert tost_welch([2.0, 2.0], [1.0, 1.0], 1.0).verdict == "better"
    assert tost_welch([0.0, 0.0], [1.0, 1.0], 1.0).verdict == "worse"
    one = tost_welch([3.0], [1.0, 2.0], 1.0)
    assert one.verdict == "inconclusive" and math.isnan(one.p_tost) and one.diff == 1.5


def test_equivalence_table_against_the_best_single_member():
    best = [-200.0, -210.0, -190.0, -205.0]
    cells = {("p", "g1", "average"): [-202.0, -198.0, -201.0, -199.0],
             ("p", "g1", "softmax_tderror"): [-400.0, -420.0, -410.0, -390.0],
             ("p", "best_single", "best_single"): best,
             ("c", "g1", "average"): [1.0, 2.0]}  # an env without a best single: no rows
    perfs = perfs_of(cells) + perfs_of({k: v for k, v in cells.items() if k[1] != "best_single"}, "alternate")
    rows = equivalence_table(perfs, {"p": None, "c": None})
    assert [(r["env"], r["group"], r["aggregation"], r["mode"]) for r in rows] == [
        ("p", "g1", "average", "alternate"), ("p", "g1", "average", "online"),
        ("p", "g1", "softmax_tderror", "alternate"), ("p", "g1", "softmax_tderror", "online")]
    r = rows[1]
    # mean best -201.25: the default margin 0.1 x 201.25 = 20.125; d = -200 + 201.25 = 1.25
    assert EQUIVALENCE_FRACTION == 0.1 and r["margin"] == pytest.approx(20.125) and r["margin_source"] == "default"
    assert (r["n"], r["n_best"], r["mean_best"], r["diff"]) == (4, 4, pytest.approx(-201.25), pytest.approx(1.25))
    e = tost_welch(cells[("p", "g1", "average")], best, 20.125)
    assert (r["p_tost"], r["p_value"], r["ci90_low"], r["verdict"]) == (e.p_tost, e.p_value, e.ci90_low, "equivalent")
    assert rows[3]["verdict"] == "worse"
    # The spec's margin, in return units: 0.5 is narrower than this spread can resolve
    tight = equivalence_table(perfs, {"p": 0.5})[1]
    assert (tight["margin"], tight["margin_source"], tight["verdict"]) == (0.5, "spec", "inconclusive")
    assert equivalence_table([p for p in perfs if p.group != "best_single"], {"p": None}) == []


def test_the_spec_states_the_margin():
    from wqe.stored_spec import StoredSpec
    from wqe.study.spec import SpecError, parse_spec

    base = ('envs = ["pendulum"]\naggregations = ["average"]\nmodes = ["online"]\nsteps = 100\n'
            'best_single = true\n[members]\nsource = "presets"\ngroups = ["3good"]\n')
    assert parse_spec("equivalence_margin = 50\n" + base).equivalence_margin == 50.0
    spec = parse_spec("equivalence_margin = { pendulum = 20 }\n" + base)
    assert StoredSpec.from_dict(spec.model_dump(mode="json")).equivalence_margin == {"pendulum": 20.0}
    assert StoredSpec.from_dict(parse_spec(base).model_dump(mode="json")).equivalence_margin == {"pendulum": None}
    for bad, why in (("equivalence_margin = -1", "greater than 0"), ("equivalence_margin = { cartpole = 2 }",
                                                                     "not in the study")):
        with pytest.raises(SpecError, match=why):
            parse_spec(bad + "\n" + base)
    with pytest.raises(SpecError, match="best_single = true"):
        parse_spec("equivalence_margin = 3\n" + base.replace("best_single = true", "best_single = false"))


# ------------------------------------------------------------------------------------------------- regret


def regret_rows(cells, aggs, modes=("online",)):
    perfs = perfs_of(cells)
    final = final_table(perfs, list(modes))
    return regret_table(final, list(modes), aggs, perfs), regret_groups_table(final, list(modes), aggs, perfs)


def test_p_lowest_is_one_for_a_clear_winner():
    cells = {("e", "g", "a"): [100, 101, 99, 100, 102], ("e", "g", "b"): [0, 1, -1, 0, 2],
             ("e", "g", "c"): [50, 51, 49, 50, 52]}
    (row,), (cell,) = regret_rows(cells, ["a", "b", "c"])
    assert (row["a_p_lowest"], row["b_p_lowest"], row["c_p_lowest"]) == (1.0, 0.0, 0.0)
    assert (row["a_ci_low"], row["a_ci_high"], row["b_ci_low"], row["b_ci_high"]) == (0.0, 0.0, 1.0, 1.0)
    # c's regret (max - c) / (max - min) stays near (100.4 - 50.4) / 100 = 0.5
    assert 0.45 < row["c_ci_low"] <= row["c"] <= row["c_ci_high"] < 0.55
    assert {k: cell[k] for k in row if k != "mode"} == {k: row[k] for k in row if k != "mode"}  # one cell: the sum


def test_identical_aggregations_split_p_lowest():
    runs = [1.0, 2.0, 3.0, 4.0, 5.0]
    cells = {(e, "g", a): v for e in ("e1", "e2") for a, v in (("x", runs), ("y", runs), ("z", [-50.0] * 5))}
    (row,), groups = regret_rows(cells, ["x", "y", "z"])
    # By symmetry each is lowest half the time (ties split); bootstrap error at most 0.5 / sqrt(B)
    for a in ("x", "y"):
        assert abs(row[f"{a}_p_lowest"] - 0.5) < 4 * 0.5 / math.sqrt(REGRET_REPS)
    assert row["z_p_lowest"] == 0.0 and row["z_ci_low"] == row["z_ci_high"] == 2.0
    for r in [row, *groups]:
        assert sum(r[f"{a}_p_lowest"] for a in "xyz") == pytest.approx(1.0)
        for a in "xyz":
            assert r[f"{a}_ci_low"] <= r[a] <= r[f"{a}_ci_high"]


def test_regret_bootstrap_equals_a_slow_reference_loop():
    rng = np.random.default_rng(2)
    aggs = ["average", "tderror", "softmax_tderror"]
    cells = {(e, g, a): rng.normal(i, 2.0, int(rng.integers(2, 6)))
             for e in ("p", "c") for g in ("g1", "g2") for i, a in enumerate(aggs)}
    cells[("c", "g2", "tderror")] = np.array([float("nan")])  # no finite run: the cell is left out
    (row,), groups = regret_rows(cells, aggs)
    B = REGRET_REPS
    # The draws as documented: one generator per (env, group, mode) cell, each aggregation in order a (B, n)
    # matrix of run indices; then every replicate computed one at a time with the scalar cell_regret.
    complete = sorted({(e, g) for e, g, _ in cells} - {("c", "g2")})
    draws = {}
    for e, g in complete:
        gen = cell_rng(0, e, g, "online")
        draws[(e, g)] = {a: gen.integers(0, len(cells[(e, g, a)]), (B, len(cells[(e, g, a)]))) for a in aggs}
    per_cell = {k: [] for k in complete}
    sums = []
    for b in range(B):
        total = dict.fromkeys(aggs, 0.0)
        for e, g in complete:
            means = {a: float(np.mean([cells[(e, g, a)][i] for i in draws[(e, g)][a][b]])) for a in aggs}
            reg = cell_regret({(e, g): means}, aggs)[(e, g)]
            per_cell[(e, g)].append(reg)
            for a in aggs:
                total[a] += reg[a]
        sums.append(total)

    def percentile(values, q):  # numpy's default (linear) quantile, by hand
        s = sorted(values)
        h = (len(s) - 1) * q
        lo = math.floor(h)
        return s[lo] + (h - lo) * (s[min(lo + 1, len(s) - 1)] - s[lo])

    def shares(reps):
        out = dict.fromkeys(aggs, 0.0)
        for r in reps:
            low = min(r.values())
            tied = [a for a in aggs if abs(r[a] - low) <= 1e-9]
            for a in tied:
                out[a] += 1 / len(tied) / len(reps)
        return out

    for r, reps in [(row, sums)] + [(next(x for x in groups if (x["env"], x["group"]) == k), per_cell[k])
                                    for k in complete]:
        for a in aggs:
            vals = [x[a] for x in reps]
            assert r[f"{a}_ci_low"] == pytest.approx(percentile(vals, 0.025), rel=1e-12, abs=1e-12)
            assert r[f"{a}_ci_high"] == pytest.approx(percentile(vals, 0.975), rel=1e-12, abs=1e-12)
            assert r[f"{a}_p_lowest"] == pytest.approx(shares(reps)[a], abs=1e-12)
    incomplete = next(x for x in groups if (x["env"], x["group"]) == ("c", "g2"))
    assert all(math.isnan(incomplete[f"{a}_p_lowest"]) for a in aggs)


def test_regret_bootstrap_is_seeded_per_cell():
    cells = {("e", "g", a): v for a, v in (("x", [1.0, 4.0, 2.0]), ("y", [3.0, 0.0, 2.5]))}
    more = {**cells, ("e", "h", "x"): [9.0, 8.0], ("e", "h", "y"): [1.0, 7.0]}
    one = regret_bootstrap(perfs_of(cells), "online", ["x", "y"])
    again = regret_bootstrap(perfs_of(cells), "online", ["x", "y"])
    grown = regret_bootstrap(perfs_of(more), "online", ["x", "y"])
    assert np.array_equal(one[("e", "g")], again[("e", "g")])  # the same every time
    assert np.array_equal(one[("e", "g")], grown[("e", "g")])  # and whatever other cells there are
    assert not np.array_equal(grown[("e", "g")], grown[("e", "h")])


def test_lowest_share_splits_ties():
    reps = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 1.0], [2.0, 1.0, 1.0 + 1e-12]])
    # row 1: a and b tie; row 2: a; row 3: b and c tie (rounding)
    assert lowest_share(reps) == pytest.approx([(0.5 + 1) / 3, (0.5 + 0.5) / 3, 0.5 / 3])


def test_iqm_is_scipys_trimmed_mean_bit_for_bit():
    rng = np.random.default_rng(4)
    for n in list(range(1, 40)) * 5:
        a = rng.normal(size=n) * rng.choice([1e-3, 1.0, 1e6])
        assert iqm(a) == float(sps.trim_mean(a, 0.25))
    assert math.isnan(iqm([]))


# -------------------------------------------------------------------------------------------------- power


def power_by_integral(n, effect, sd, alpha=0.05):
    """The noncentral t's definition, T = (Z + nc) / sqrt(V / df), integrated over V ~ chi2(df)."""
    df, nc = n - 1, effect * math.sqrt(n) / sd
    crit = sps.t.ppf(1 - alpha / 2, df)

    def rejects(v):
        s = crit * math.sqrt(v / df)
        return (sps.norm.sf(s - nc) + sps.norm.cdf(-s - nc)) * sps.chi2.pdf(v, df)

    # over V's central mass only (all but 2e-15 of it), where quad finds the peak even at a large df
    lo, hi = sps.chi2.ppf(1e-15, df), sps.chi2.isf(1e-15, df)
    return integrate.quad(rejects, lo, hi, points=[df], limit=200, epsabs=1e-12, epsrel=1e-10)[0]


def test_power_is_the_noncentral_t():
    for n, effect, sd, alpha in ((2, 1.0, 1.0, 0.05), (5, 0.7, 1.3, 0.05), (10, 1.0, 1.0, 0.05),
                                 (30, 50.0, 120.0, 0.05), (200, 0.1, 0.5, 0.05), (4, 3.75, 1.0, 0.01)):
        # the last: scipy's nct.cdf(-crit) is NaN there (a lower tail below 1e-16)
        assert paired_t_power(n, effect, sd, alpha) == pytest.approx(power_by_integral(n, effect, sd, alpha),
                                                                     rel=1e-6, abs=1e-9)
        assert paired_t_power(n, -effect, sd, alpha) == pytest.approx(paired_t_power(n, effect, sd, alpha))
    assert paired_t_power(10, 0.0, 1.0) == pytest.approx(0.05)  # no effect: the test's level


def test_pairs_needed_is_the_first_n_with_enough_power():
    # Cohen's d = 0.2, 0.5, 0.8, 1 with power 0.8 at alpha 0.05 (two-sided): the textbook 199, 34, 15, 10
    assert [pairs_needed(d, 1.0) for d in (0.2, 0.5, 0.8, 1.0)] == [199, 34, 15, 10]
    for effect, sd, power, alpha in ((30.0, 100.0, 0.8, 0.05), (1.0, 2.0, 0.9, 0.01), (5.0, 1.0, 0.8, 0.05)):
        n = pairs_needed(effect, sd, power, alpha)
        assert power_by_integral(n, effect, sd, alpha) >= power - 1e-9
        assert n == 2 or power_by_integral(n - 1, effect, sd, alpha) < power
    # Large n: the normal approximation ((z_{a/2} + z_b) sd / effect)^2, which the t's heavier tails exceed by
    # about z_{a/2}^2 / 2 = 1.9 pairs
    for ratio in (10.0, 30.0):
        normal = ((sps.norm.ppf(0.975) + sps.norm.ppf(0.8)) * ratio) ** 2
        assert 0 <= pairs_needed(1.0, ratio) - normal <= 3
    assert pairs_needed(1e-6, 1e3) is None  # past MOST_PAIRS


def test_detectable_effect_is_where_power_reaches_the_target():
    for n, sd in ((10, 1.0), (30, 87.0), (3, 2.0)):
        e = detectable_effect(n, sd)
        assert power_by_integral(n, e, sd) == pytest.approx(0.8, abs=1e-6)
        assert pairs_needed(e * (1 + 1e-6), sd) == n
    assert detectable_effect(10, 0.0) == 0.0 and math.isnan(detectable_effect(1, 1.0))
    for power, alpha in ((0.03, 0.05), (1.0, 0.05), (0.8, 0.0)):
        with pytest.raises(ValueError):
            check_targets(power, alpha)


def test_plan_rows_from_a_paired_table():
    rng = np.random.default_rng(9)
    a = rng.normal(0, 1, 8)
    perfs = perfs_of({("e", "g", "x"): a + 3, ("e", "g", "y"): a + rng.normal(0, 2, 8)})
    (row,) = paired_groups_table(perfs, ["x", "y"])
    (plan,) = plan_rows([row], 1.5)
    assert (plan["group"], plan["n"], plan["sd_diff"]) == ("g", 8, row["sd_diff"])
    assert plan["pairs_needed"] == pairs_needed(1.5, row["sd_diff"])
    assert plan["power_now"] == pytest.approx(power_by_integral(8, 1.5, row["sd_diff"]), rel=1e-6)
    assert plan["detectable"] == pytest.approx(detectable_effect(8, row["sd_diff"]))


# ------------------------------------------------------------------------- through the store, CLI, report

PLAN_SPEC = """
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 4
steps = 300
test_interval = 1
metric_window = 2
best_single = true
equivalence_margin = 2.0

[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8, observation_steps = 100 }
[members.groups]
g1 = [{ learning_rate = 1e-3 }, { activation = "softmax" }]
[members.best_single]
learning_rate = 1e-3
"""
# g1: d = average - softmax_tderror = [-4, -2, -5, -1]: mean -3, sd sqrt(10 / 3) = 1.825742
PLAN_RESULTS = {("g1", "average"): [1.0, 3.0, 2.0, 4.0], ("g1", "softmax_tderror"): [5.0, 5.0, 7.0, 5.0],
                ("best_single", "best_single"): [2.0, 3.0, 2.5, 2.5]}


@pytest.fixture(scope="module")
def plan_db(tmp_path_factory):
    from helpers import new_study
    from test_web import GROUPS_SPEC, fake_results

    url = f"sqlite:///{tmp_path_factory.mktemp('plan') / 'wqe.db'}"
    new_study(url, PLAN_SPEC, "pilot")
    fake_results(url, "pilot", PLAN_RESULTS)
    new_study(url, GROUPS_SPEC, "nothing yet")
    return url


def test_plan_cli_prints_the_pairs_needed(plan_db):
    import json
    import subprocess
    import sys

    from helpers import SUBPROCESS_ENV

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "wqe.cli", "study", "plan", *args, "--db", plan_db],
                              capture_output=True, text=True, timeout=300, env=SUBPROCESS_ENV)

    sd = math.sqrt(10 / 3)
    out = cli("pilot", "--effect", "1.5", "--json")
    assert out.returncode == 0, out.stderr
    plan = json.loads(out.stdout)
    assert (plan["table"], plan["effect"], plan["power"], plan["alpha"]) == ("paired_groups", 1.5, 0.8, 0.05)
    (row,) = plan["rows"]
    assert (row["group"], row["a"], row["b"], row["n"], row["mean_diff"]) == ("g1", "average", "softmax_tderror", 4,
                                                                             -3.0)
    assert row["sd_diff"] == pytest.approx(sd)
    assert row["pairs_needed"] == pairs_needed(1.5, sd) and row["detectable"] == pytest.approx(detectable_effect(4, sd))
    text = cli("pilot", "--effect", "1.5", "--power", "0.9", "--alpha", "0.01")
    assert text.returncode == 0, text.stderr
    assert "| g1 | online | average | softmax_tderror | run | 4 |" in text.stdout
    assert f"| {pairs_needed(1.5, sd, 0.9, 0.01)} |" in text.stdout
    for args, why in ((("pilot", "--effect", "-1"), "--effect must be a positive"),
                      (("pilot", "--effect", "1", "--power", "0.01"), "power must lie between"),
                      (("pilot", "--effect", "1", "--alpha", "1.5"), "alpha must lie between"),
                      (("nothing yet", "--effect", "1"), "no comparison with 2 finished pairs"),
                      (("nope", "--effect", "1"), "nope")):
        bad = cli(*args)
        assert bad.returncode == 2 and why in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_exports_and_report_carry_the_new_columns(plan_db, tmp_path):
    import csv

    from wqe.analysis.exports import export_table, write_csv
    from wqe.report import write_report
    from wqe.store.engine import make_engine, sessions
    from wqe.study.queue import get_study

    with sessions(make_engine(plan_db))() as s:
        study = get_study(s, "pilot")
        cols, (eq, *_) = export_table(s, study, "equivalence")
        # g1 average [1, 3, 2, 4] (mean 2.5) against the best single [2, 3, 2.5, 2.5] (mean 2.5): d = 0 at the
        # spec's margin 2; Welch se = sqrt(5/3 / 4 + 1/6 / 4) = 0.677003 on 3.6 df: the 90% CI is within +-2
        assert (eq["diff"], eq["margin"], eq["margin_source"], eq["verdict"]) == (0.0, 2.0, "spec", "equivalent")
        e = tost_welch([1.0, 3.0, 2.0, 4.0], [2.0, 3.0, 2.5, 2.5], 2.0)
        assert eq["p_tost"] == pytest.approx(e.p_tost)
        with open(tmp_path / "eq.csv", "w", newline="") as fh:
            write_csv(fh, cols, [eq])
        assert next(csv.DictReader(open(tmp_path / "eq.csv")))["verdict"] == "equivalent"
        (pg,) = export_table(s, study, "paired_groups")[1]
        assert pg["p_value"] == pytest.approx(sps.ttest_rel([1, 3, 2, 4], [5, 5, 7, 5]).pvalue) == pg["p_holm"]
        files = write_report(s, study, tmp_path / "rep")
    names = {p.name for p in files}
    assert {"equivalence.csv", "equivalence.md"} <= names
    index = (tmp_path / "rep" / "README.md").read_text()
    assert "TOST" in index and "| p_holm |" in index and "average_p_lowest" in index and "| equivalent |" in index
