"""The analysis tables as pure functions of records built by hand: no database, no session.

The numbers are worked by hand in the comments (t(0.975, 1) = 12.7062, t(0.975, 3) = 3.182446).
"""

import math

import pytest

from wqe.analysis import tuning
from wqe.analysis.exports import export_rows
from wqe.analysis.runs import EnsembleRecord, PointRecord, RunRecord, StudyRecords, TrialRecord, run_performances
from wqe.analysis.credit import credit_table
from wqe.analysis.tables import summary_tables
from wqe.stored_spec import METRIC_WINDOW, StoredSpec

SPEC = {"envs": ["pendulum"], "members": {"source": "inline"}, "aggregations": ["average", "softmax_tderror"],
        "modes": ["online"], "steps": 200, "metric_window": 2}
# (group, aggregation, replicate) -> the tests after step 0: (return, W, choices); as in test_evidence's credit study
POINTS = {
    ("three", "softmax_tderror", 0): [(10.0, [0.5, 0.3, 0.2], [2, 1, 1]), (20.0, [0.6, 0.3, 0.1], [3, 1, 0])],
    ("three", "softmax_tderror", 1): [(30.0, [0.4, 0.4, 0.2], [1, 2, 1]), (40.0, [0.4, 0.5, 0.1], [1, 2, 1])],
    ("three", "average", 0): [(12.0, [1 / 3] * 3, [4, 0, 0]), (12.0, [1 / 3] * 3, [4, 0, 0])],
    ("three", "average", 1): [(30.0, [1 / 3] * 3, [4, 0, 0]), (30.0, [1 / 3] * 3, [4, 0, 0])],
    ("one-scale", "softmax_tderror", 0): [(0.0, [0.7, 0.3], [3, 1]), (0.0, [0.7, 0.3], [3, 1])],
    ("one-scale", "softmax_tderror", 1): [(0.0, [0.9, 0.1], [4, 0]), (0.0, [0.5, 0.5], [2, 2])],
    ("one-scale", "average", 0): [(1.0, [0.5, 0.5], [2, 2]), (1.0, [0.5, 0.5], [2, 2])],
    ("one-scale", "average", 1): [(1.0, [0.5, 0.5], [2, 2]), (1.0, [0.5, 0.5], [2, 2])],
}
MEMBERS = {"three": ({"reward_scale": 0.1, "role": "good"}, {"reward_scale": 0.01, "role": "bad"},
                     {"reward_scale": 1.0, "role": "bad"}),
           "one-scale": ({"reward_scale": 0.1, "role": "good"}, {"reward_scale": 0.1, "role": "bad"})}


def run(i, group, agg, rep, status="done", ensemble_id=0, steps=200, compute=None, mode="online"):
    return RunRecord(i, "pendulum", group, agg, mode, 1000 + rep, rep, ensemble_id, status, steps, steps, compute)


def credit_records():
    ens = {k: EnsembleRecord(k, "pendulum", g, MEMBERS[g]) for k, g in enumerate(MEMBERS, start=1)}
    ids = {e.group: e.id for e in ens.values()}
    runs, points = [], {}
    for i, ((group, agg, rep), tests) in enumerate(POINTS.items(), start=1):
        runs.append(run(i, group, agg, rep, ensemble_id=ids[group]))
        n = len(MEMBERS[group])
        # the step-0 test is outside the window: its choices would change every share if counted
        points[i] = (PointRecord(i, 0, 0, 0, -99.0, [1 / n] * n, [100] * n, [0.0] * n),) + tuple(
            PointRecord(i, k + 1, 100 * (k + 1), k + 1, ret, w, ch, [0.0] * 3) for k, (ret, w, ch) in enumerate(tests))
    # A run still training, with points: the tables read done runs only, whatever points were loaded.
    runs.append(run(99, "three", "softmax_tderror", 2, status="running", ensemble_id=ids["three"]))
    points[99] = (PointRecord(99, 1, 100, 1, 1e6, [1.0, 0.0, 0.0], [9, 0, 0], [0.0] * 3),)
    return StudyRecords(StoredSpec.from_dict(SPEC), tuple(runs), points, ens)


def test_the_spec_view_defaults_once():
    spec = StoredSpec.from_dict({k: v for k, v in SPEC.items() if k != "metric_window"})
    assert spec.metric_window == METRIC_WINDOW == 20 and spec.kind == "ensembles" and not spec.is_tuning
    assert spec.td_units == ("scaled",) and spec.steps == {"pendulum": 200} and spec.runs == {"pendulum": 1}
    both = StoredSpec.from_dict({**SPEC, "td_units": ["scaled", "env"], "steps": {"pendulum": 7}})
    assert both.has_env_td and both.aggregation_labels() == ["average", "softmax_tderror", "softmax_tderror@env"]
    assert both.steps["pendulum"] == 7 and both.tuning is None


def test_credit_from_records_hand_computed():
    one, three = credit_table(credit_records())  # average has no W; the running run is not counted
    assert (three["group"], three["aggregation"], three["n"], three["members"], three["good"]) == (
        "three", "softmax_tderror", 2, 3, 1)
    assert three["uniform_good"] == pytest.approx(1 / 3)
    assert three["w_good"] == pytest.approx(0.5)  # final W: 0.6 and 0.4
    assert three["w_good_ci_high"] - 0.5 == pytest.approx(12.7062 * 0.1, rel=1e-4)  # t(0.975, 1) x sd/sqrt(2)
    assert three["choice_good"] == pytest.approx((5 / 8 + 2 / 8) / 2)  # window: the last 2 tests
    assert three["min_scale"] == pytest.approx(0.01)
    assert three["w_min_scale"] == pytest.approx(0.4)  # the bad rs0.01 member: 0.3 and 0.5
    assert three["choice_min_scale"] == pytest.approx((2 / 8 + 4 / 8) / 2)
    assert one["w_good"] == pytest.approx(0.6) and one["choice_good"] == pytest.approx((6 / 8 + 6 / 8) / 2)
    assert math.isnan(one["w_min_scale"])  # every member has the smallest scale


def test_final_regret_and_paired_from_records_hand_computed():
    data = credit_records()
    perfs = run_performances(data.runs, data.points, data.spec.metric_window)
    assert len(perfs) == 8  # done runs only
    # performance: the mean of the last 2 tests after step 0
    # three: softmax_tderror 15, 35 (mean 25); average 12, 30 (mean 21). one-scale: softmax 0, 0; average 1, 1
    tabs = summary_tables(data.spec, perfs, ("final", "regret", "paired"))
    means = {(r["group"], r["aggregation"]): r["mean"] for r in tabs["final"]}
    assert means == {("one-scale", "average"): 1.0, ("one-scale", "softmax_tderror"): 0.0,
                     ("three", "average"): 21.0, ("three", "softmax_tderror"): 25.0}
    # Eq. 11 per cell: three: average (25 - 21) / 4 = 1, softmax 0; one-scale: average 0, softmax (1 - 0) / 1 = 1
    (regret,) = tabs["regret"]
    assert {k: regret[k] for k in ("mode", "average", "softmax_tderror")} == {"mode": "online", "average": 1.0,
                                                                              "softmax_tderror": 1.0}
    # The bootstrap: one-scale always has average 0, softmax 1. In three, resampled means are softmax 15 / 25 / 35
    # and average 12 / 21 / 30 with chances 1/4, 1/2, 1/4 (never tied): softmax is ahead with chance
    # 1/16 + 1/2 x 3/4 + 1/4 = 11/16. So the sums are average 1, softmax 1 (11/16: a tie, split) or average 0,
    # softmax 2 (5/16): average's p_lowest 5/16 + 11/32 = 21/32, softmax's 11/32; intervals [0, 1] and [1, 2].
    assert {k: regret[k] for k in ("average_ci_low", "average_ci_high", "softmax_tderror_ci_low",
                                   "softmax_tderror_ci_high")} == {"average_ci_low": 0.0, "average_ci_high": 1.0,
                                                                  "softmax_tderror_ci_low": 1.0,
                                                                  "softmax_tderror_ci_high": 2.0}
    # sd of the split indicator: sqrt(5/16 + 11/64 - (21/32)^2) / sqrt(2000) = 0.0052; 0.03 is 5.8 of them
    assert regret["average_p_lowest"] == pytest.approx(21 / 32, abs=0.03)
    assert regret["average_p_lowest"] + regret["softmax_tderror_p_lowest"] == pytest.approx(1.0)
    # paired by run (fixed groups): d = average - softmax = [1, 1, -3, -5] over (group, replicate); mean -1.5,
    # deviations 2.5 2.5 -1.5 -3.5, squares 27, var 9, sd 3, se 1.5, half 3.182446 x 1.5 = 4.773669
    (pair,) = tabs["paired"]
    assert (pair["a"], pair["b"], pair["unit"], pair["n"]) == ("average", "softmax_tderror", "run", 4)
    assert (pair["mean_a"], pair["mean_b"], pair["mean_diff"]) == pytest.approx((11.0, 12.5, -1.5))
    assert (pair["ci_low"], pair["ci_high"]) == pytest.approx((-6.273669, 3.273669), abs=1e-5)
    # t = -1.5 / 1.5 = -1 on 3 df: t3's cdf is 1/2 + (x / (1 + t^2 / 3) + atan x) / pi with x = t / sqrt 3, so
    # P(|T| > 1) = 1 - 2 (0.4330127 + pi / 6) / pi = 0.3910022; one row: Holm changes nothing
    assert (pair["sd_diff"], pair["p_value"], pair["p_holm"]) == pytest.approx((3.0, 0.3910022, 0.3910022), abs=1e-6)
    assert export_rows(data, "regret") == (["mode", "average", "softmax_tderror", "average_ci_low", "average_ci_high",
                                            "average_p_lowest", "softmax_tderror_ci_low", "softmax_tderror_ci_high",
                                            "softmax_tderror_p_lowest"], tabs["regret"])


def test_tuning_tables_from_records_hand_computed():
    spec = StoredSpec.from_dict({"kind": "tuning", "envs": ["pendulum"], "members": {"source": "random"},
                                 "aggregations": ["average"], "modes": ["online"], "steps": 100, "metric_window": 1,
                                 "tuning": {"tuners": ["tpe"], "trials": 3, "seeds": 1}})
    runs = (run(1, "tune-tpe", "single", 0, steps=100, compute=3600.0),
            run(2, "tune-tpe", "single", 1, status="pruned", steps=100),
            run(3, "tune-tpe", "single", 2, steps=100, compute=7200.0),
            run(4, "best-tpe", "single", 0, steps=100, compute=3600.0))

    def pts(i, *tests):
        return tuple(PointRecord(i, k, step, k, ret, [None], [1], [None]) for k, (step, ret) in enumerate(tests))

    points = {1: pts(1, (50, 1.0), (100, 5.0)), 2: pts(2, (50, 0.0)), 3: pts(3, (50, 2.0), (100, 7.0)),
              4: pts(4, (50, 3.0), (100, 6.0))}
    trials = tuple(TrialRecord(i, "tpe", 0, role, number, told, {"lr": number}) for i, role, number, told in (
        (1, "trial", 0, "complete"), (2, "trial", 1, "pruned"), (3, "trial", 2, "complete"),
        (4, "retrain", 2, "retrain")))
    data = StudyRecords(spec, runs, points, {}, trials)
    cols, rows = tuning.trials_table(data)
    assert cols[-1] == "lr" and [r["run_id"] for r in rows] == [1, 2, 3, 4]  # trials by number, then the retrain
    # value: the last test (window 1); a pruned trial has none and spent the steps of its last test
    assert [(r["value"], r["env_steps"], r["best_so_far"]) for r in rows] == [
        (5.0, 100, 5.0), (None, 50, 5.0), (7.0, 100, 7.0), (6.0, 100, None)]
    table = tuning.tuning_table(data)
    stream = [(r["trials"], r["env_steps"], r["compute_hours"], r["mean"]) for r in table if r["kind"] == "stream"]
    assert stream == [(1, 100, 1.0, 5.0), (2, 150, 1.0, 5.0), (3, 250, 3.0, 7.0)]
    (retrain,) = [r for r in table if r["kind"] == "retrain"]
    assert (retrain["n"], retrain["mean"], retrain["trials"], retrain["env_steps"]) == (1, 6.0, 3, 250.0)
    assert not [r for r in table if r["kind"] == "ensemble"]  # no random ensembles in these records


def test_the_computing_modules_never_load():
    # Loading apart from computing: only runs.py (the loaders) and exports.py (which calls them) see the store;
    # tables and tuning never import each other (they both take runs.py's records).
    import ast
    from pathlib import Path

    import wqe.analysis

    pkg = Path(wqe.analysis.__file__).parent

    def imports(name):
        out = set()
        for node in ast.walk(ast.parse((pkg / f"{name}.py").read_text())):
            if isinstance(node, ast.Import):
                out |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        return out

    for name in ("tables", "tuning", "series", "stats", "regret", "power"):
        bad = {m for m in imports(name) if m.split(".")[0] == "sqlalchemy" or m.split(".")[:2] == ["wqe", "store"]}
        assert not bad, f"analysis/{name}.py imports {bad}"
    assert not {m for m in imports("tables") if m.startswith("wqe.analysis.tuning")}
    assert not {m for m in imports("tuning") if m.startswith("wqe.analysis.tables")}
