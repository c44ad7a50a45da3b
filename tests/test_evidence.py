"""The evidence studies' machinery: TD errors in both units in one study (the reward-scale control)."""

import re

import pytest

from helpers import new_study
from wqe.study.spec import SpecError, expand, parse_spec

BOTH_UNITS = """
description = "both TD units"
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 2
steps = 400
test_interval = 1
metric_window = 2
td_units = ["scaled", "env"]

[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8, observation_steps = 100 }
[members.groups]
same-scale = [{ learning_rate = 1e-3, reward_scale = 1.0 }, { activation = "softmax", reward_scale = 1.0 }]
two-scales = [{ learning_rate = 1e-3, reward_scale = 0.1 }, { activation = "softmax", reward_scale = 1.0 }]
"""


def test_both_td_units_expand_into_labelled_paired_runs():
    spec = parse_spec(BOTH_UNITS)
    assert spec.aggregation_labels() == ["average", "softmax_tderror", "softmax_tderror@env"]
    _, runs = expand(spec)
    assert len(runs) == 2 * 3 * 2
    cells = {(r.group, r.aggregation): (r.config["aggregation"], r.config["td_units"]) for r in runs}
    assert cells[("two-scales", "softmax_tderror@env")] == ("softmax_tderror", "env")
    assert cells[("two-scales", "softmax_tderror")] == ("softmax_tderror", "scaled")
    assert cells[("two-scales", "average")] == ("average", "scaled")
    # Common random numbers: the variant's replicate r has the scaled run's seed.
    seeds = {(r.group, r.aggregation, r.replicate): r.seed for r in runs}
    assert all(seeds[(g, "softmax_tderror@env", i)] == seeds[(g, "softmax_tderror", i)]
               for g in ("same-scale", "two-scales") for i in range(2))
    with pytest.raises(SpecError, match="scaled"):
        parse_spec(BOTH_UNITS.replace('["scaled", "env"]', '["env", "scaled"]'))
    assert parse_spec(BOTH_UNITS.replace('["scaled", "env"]', '["env"]')).aggregation_labels() == \
        ["average", "softmax_tderror"]


def test_env_units_change_nothing_where_every_reward_scale_is_one(tmp_path):
    # TD in env units is TD divided by the member's reward scale: with scale 1 for all, the variant's runs are
    # the scaled runs bit for bit; with two scales W learns from other numbers, and the tables hold both.
    from sqlalchemy import select

    from wqe.analysis.exports import export_table
    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import Run, TestPoint
    from wqe.study.queue import get_study
    from wqe.study.worker import CheckpointSettings, work

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    new_study(url, BOTH_UNITS, "u")
    work(url, pack=6, checkpoints=CheckpointSettings(None, 0.0))
    with sessions(make_engine(url))() as s:
        runs = s.scalars(select(Run)).all()
        assert {r.status for r in runs} == {"done"}
        trace = {}
        for r in runs:
            pts = s.scalars(select(TestPoint).where(TestPoint.run_id == r.id).order_by(TestPoint.idx)).all()
            trace[(r.group_name, r.aggregation, r.replicate)] = [(p.ret, p.weights, p.mean_abs_td) for p in pts]
        for i in range(2):
            assert trace[("same-scale", "softmax_tderror@env", i)] == trace[("same-scale", "softmax_tderror", i)]
            assert trace[("two-scales", "softmax_tderror@env", i)] != trace[("two-scales", "softmax_tderror", i)]
        study = get_study(s, "u")
        # Eq. 11 compares the spec's set (Table 2's); the env-unit variant has tables of its own.
        from wqe.analysis.runs import load_performances
        from wqe.analysis.regret import regret_stat_columns, regret_table

        cols, regret = export_table(s, study, "regret")
        env_cols, regret_env = export_table(s, study, "regret_env")
        _, final = export_table(s, study, "final")
        perfs = load_performances(s, study)
        assert cols == ["mode", "average", "softmax_tderror", *regret_stat_columns(["average", "softmax_tderror"])]
        assert env_cols == ["mode", "average", "softmax_tderror@env",
                            *regret_stat_columns(["average", "softmax_tderror@env"])]
        assert regret == regret_table(final, ["online"], ["average", "softmax_tderror"], perfs)
        assert regret_env == regret_table(final, ["online"], ["average", "softmax_tderror@env"], perfs)
        assert all(sorted(r[c] for c in cols[1:3]) in ([0.0, 2.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0])
                   for r in regret)  # 2 cells, each 0 for its best and 1 for its worst
        assert export_table(s, get_study(s, "u"), "regret_groups_env")[1]
        _, paired = export_table(s, study, "paired")
        assert {(r["a"], r["b"]) for r in paired} >= {("softmax_tderror", "softmax_tderror@env"),
                                                     ("average", "softmax_tderror@env")}


def _shipped_specs():
    from wqe.study.spec import shipped_spec_dirs

    return sorted(p for d in shipped_spec_dirs() for p in d.glob("*.toml"))


def test_every_shipped_spec_states_its_cost():
    specs = _shipped_specs()
    assert len(specs) >= 10
    for p in specs:
        header = "".join(line for line in p.read_text().splitlines(True) if line.startswith("#"))
        assert "cost" in header.lower(), f"{p.name}: its header comment does not say what it costs"
        assert "COST" not in header and "ESTIMATE" not in header, f"{p.name}: a cost placeholder left in"
        # the cost is a measured estimate, not a hand-written guess: it names the command, its CPU-hours
        # and wall time on a number of workers, and the machine and commit it was measured on
        flat = " ".join(line.lstrip("#").strip() for line in header.splitlines())
        assert "platform study estimate" in flat, f"{p.name}: its cost is not `platform study estimate`'s"
        assert re.search(r"[0-9.]+ CPU-hours", flat), f"{p.name}: its estimate gives no CPU-hours"
        assert re.search(r"[0-9.]+ (s|min|h|days) on [0-9]+ workers", flat), f"{p.name}: its estimate gives no wall time"
        assert re.search(r"(AMD EPYC|Intel|Xeon)", flat), f"{p.name}: its estimate names no machine"
        assert re.search(r"commit [0-9a-f]{7}", flat), f"{p.name}: its estimate names no commit"


@pytest.mark.slow
@pytest.mark.parametrize("path", _shipped_specs(), ids=lambda p: p.stem)
def test_every_shipped_spec_creates_and_trains(path, tmp_path):
    # The full-size specs stay runnable: each is created as shipped (its tasks made, its members resolved,
    # a tuning spec's tuners started), then one of its runs trains a few hundred steps and stores its curve.
    from sqlalchemy import select

    from wqe.store.engine import make_engine, sessions, upgrade
    from wqe.store.models import EpisodeReturn, Run, TestPoint
    from wqe.study import queue
    from wqe.study.create import create_study
    from wqe.study.spec import check_envs, parse_spec
    from wqe.study.worker import CheckpointSettings, train_claimed

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    engine = make_engine(url)
    upgrade(engine)
    factory = sessions(engine)
    spec = parse_spec(path.read_text(), str(path))
    check_envs(spec, str(path))
    with factory() as s:
        study = create_study(s, path.stem, path.stem, path.read_text(), spec, {})
        total = s.query(Run).filter(Run.study_id == study.id).count()
        assert total >= 1
        # A few hundred steps of its first run: shorten just that run (its config as stored otherwise).
        first = s.scalars(select(Run).where(Run.study_id == study.id).order_by(Run.id)).first()
        first.config = {**first.config, "steps": 300, "test_steps": 100}
        first.steps_total = 300
        s.commit()
        claim = queue.claim(s, "smoke:1", [study.id])
        s.commit()
    assert claim.run_id == first.id
    train_claimed(factory, [claim], "smoke:1", checkpoints=CheckpointSettings(None, 0.0))
    with factory() as s:
        run = s.get(Run, first.id)
        assert run.status == "done", run.error
        tests = s.scalars(select(TestPoint).where(TestPoint.run_id == run.id).order_by(TestPoint.idx)).all()
        assert [t.step for t in tests] == [0, 100, 200, 300]
        assert all(len(t.weights) == len(t.choices) >= 1 for t in tests)
        assert sum(sum(t.choices) for t in tests) > 0
        episodes = s.scalars(select(EpisodeReturn).where(EpisodeReturn.run_id == run.id)).all()
        assert all(0 < e.step <= 300 for e in episodes)
        assert run.performance is not None


def test_inline_best_single_is_the_given_member_alone():
    text = BOTH_UNITS.replace('td_units = ["scaled", "env"]', "best_single = true") + \
        '[members.best_single]\nlearning_rate = 1e-3\nreward_scale = 0.1\nlabel = "the good one"\n'
    spec = parse_spec(text)
    plans, runs = expand(spec)
    assert [p.group for p in plans][-1] == "best_single"
    (m,) = plans[-1].members
    assert (m.label, m.lr_actor, m.reward_scale, m.hidden1, m.observation_steps) == ("the good one", 1e-3, 0.1, 8, 100)
    base = [r for r in runs if r.group == "best_single"]
    assert len(base) == 2 and {r.mode for r in base} == {"online"}
    with pytest.raises(SpecError, match="members.best_single"):
        parse_spec(BOTH_UNITS.replace('td_units = ["scaled", "env"]', "best_single = true"))
    with pytest.raises(SpecError, match="best_single = true"):
        parse_spec(BOTH_UNITS + '[members.best_single]\nhidden1 = 8\n')
    with pytest.raises(SpecError, match="hidden1"):
        parse_spec(text.replace("reward_scale = 0.1\nlabel", "hidden1 = 0\nlabel"))


def test_robust_pools_random_ensembles_per_env_hand_computed():
    # Random ensembles are one sample: normalised over all of an env's runs (min 0, max 40), not per ensemble
    # (where each of its two runs would become 0 or 1).
    from wqe.analysis.tables import RunPerf, robust_table

    a, b = [10.0, 20.0, 30.0], [0.0, 15.0, 40.0]
    perfs = [RunPerf(i, "e", f"random-{k}", agg, "online", k, 0, v) for i, (k, agg, v) in enumerate(
        [(k, "softmax_tderror", a[k]) for k in range(3)] + [(k, "average", b[k]) for k in range(3)])]
    pooled = {r["aggregation"]: r for r in robust_table(perfs, ["online"], ["softmax_tderror", "average"], True)}
    assert pooled["softmax_tderror"]["iqm"] == pytest.approx(0.5)  # [0.25, 0.5, 0.75]; 25% of 3 trims none
    assert pooled["average"]["iqm"] == pytest.approx((0 + 0.375 + 1) / 3)
    # P(a run of softmax_tderror beats one of average): 10 > 0; 20 > 0, 15; 30 > 0, 15 -> 5 of 9.
    assert pooled["softmax_tderror"]["p_improve_vs_average"] == pytest.approx(5 / 9)
    per_group = {r["aggregation"]: r for r in robust_table(perfs, ["online"], ["softmax_tderror", "average"])}
    assert per_group["softmax_tderror"]["iqm"] == pytest.approx(2 / 3)  # [1, 1, 0]: each pair is 0 or 1
    from wqe.analysis.tables import paired_groups_table

    # one ensemble per random group: nothing to pair within a group (the study's pairing is by ensemble)
    assert paired_groups_table(perfs, ["softmax_tderror", "average"]) == []


CREDIT_SPEC = """
description = "credit"
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 2
steps = 200
test_interval = 1
metric_window = 2

[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8 }
[members.groups]
three = [{ reward_scale = 0.1, role = "good" }, { reward_scale = 0.01, role = "bad" }, { reward_scale = 1.0, role = "bad" }]
one-scale = [{ reward_scale = 0.1, role = "good" }, { reward_scale = 0.1, role = "bad" }]
"""
# (group, aggregation, replicate) -> the tests after step 0: (return, final-or-not W, choices)
CREDIT_POINTS = {
    ("three", "softmax_tderror", 0): [(10.0, [0.5, 0.3, 0.2], [2, 1, 1]), (20.0, [0.6, 0.3, 0.1], [3, 1, 0])],
    ("three", "softmax_tderror", 1): [(30.0, [0.4, 0.4, 0.2], [1, 2, 1]), (40.0, [0.4, 0.5, 0.1], [1, 2, 1])],
    ("three", "average", 0): [(12.0, [1 / 3] * 3, [4, 0, 0]), (12.0, [1 / 3] * 3, [4, 0, 0])],
    ("three", "average", 1): [(30.0, [1 / 3] * 3, [4, 0, 0]), (30.0, [1 / 3] * 3, [4, 0, 0])],
    ("one-scale", "softmax_tderror", 0): [(0.0, [0.7, 0.3], [3, 1]), (0.0, [0.7, 0.3], [3, 1])],
    ("one-scale", "softmax_tderror", 1): [(0.0, [0.9, 0.1], [4, 0]), (0.0, [0.5, 0.5], [2, 2])],
    ("one-scale", "average", 0): [(1.0, [0.5, 0.5], [2, 2]), (1.0, [0.5, 0.5], [2, 2])],
    ("one-scale", "average", 1): [(1.0, [0.5, 0.5], [2, 2]), (1.0, [0.5, 0.5], [2, 2])],
}


def test_credit_and_paired_groups_hand_computed(tmp_path):
    # W's credit to the good member and to the smallest reward scale, from the last test's W and the window's
    # action choices; and paired differences within each group. Every number below is worked by hand.
    from sqlalchemy import select

    from wqe.analysis.exports import export_table
    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import Run, Study, TestPoint

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    new_study(url, CREDIT_SPEC, "credit")
    with sessions(make_engine(url))() as s:
        study = s.scalar(select(Study))
        for run in s.scalars(select(Run).where(Run.study_id == study.id)):
            n = 3 if run.group_name == "three" else 2
            # the step-0 test is outside the window: its choices would change every share if counted
            s.add(TestPoint(run_id=run.id, idx=0, step=0, episode=0, ret=-99.0, weights=[1 / n] * n,
                            choices=[100] * n, mean_abs_td=[0.0] * n))
            for i, (ret, w, ch) in enumerate(CREDIT_POINTS[(run.group_name, run.aggregation, run.replicate)]):
                s.add(TestPoint(run_id=run.id, idx=i + 1, step=100 * (i + 1), episode=i + 1, ret=ret, weights=w,
                                choices=ch, mean_abs_td=[0.0] * n))
            run.status = "done"
        s.commit()
        _, credit = export_table(s, study, "credit")
        _, curve = export_table(s, study, "credit_curve")
        _, pairs = export_table(s, study, "paired_groups")
    assert [(r["group"], r["aggregation"]) for r in credit] == [("one-scale", "softmax_tderror"),
                                                                 ("three", "softmax_tderror")]  # average has no W
    one, three = credit
    assert (three["n"], three["members"], three["good"], three["uniform_good"]) == (2, 3, 1, pytest.approx(1 / 3))
    assert three["w_good"] == pytest.approx(0.5)  # final W: 0.6 and 0.4
    assert three["w_good_ci_high"] - 0.5 == pytest.approx(12.7062 * 0.1, rel=1e-4)  # t(0.975, 1) x sd/sqrt(2)
    assert three["choice_good"] == pytest.approx((5 / 8 + 2 / 8) / 2)
    assert three["min_scale"] == pytest.approx(0.01)
    assert three["w_min_scale"] == pytest.approx(0.4)  # the bad rs0.01 member: 0.3 and 0.5
    assert three["choice_min_scale"] == pytest.approx((2 / 8 + 4 / 8) / 2)
    assert one["w_good"] == pytest.approx(0.6) and one["choice_good"] == pytest.approx((6 / 8 + 6 / 8) / 2)
    assert one["w_min_scale"] != one["w_min_scale"]  # NaN: every member has the smallest scale
    # The same shares at every test (step 0 included): three's good member 1/3, then (0.5+0.4)/2, (0.6+0.4)/2;
    # its rs0.01 member 1/3, then (0.3+0.4)/2, (0.3+0.5)/2; the last test is the credit table's final W.
    three_curve = [r for r in curve if r["group"] == "three"]
    assert [(r["test"], r["step"], r["n"]) for r in three_curve] == [(0, 0, 2), (1, 100, 2), (2, 200, 2)]
    assert [r["w_good"] for r in three_curve] == pytest.approx([1 / 3, 0.45, 0.5])
    assert [r["w_min_scale"] for r in three_curve] == pytest.approx([1 / 3, 0.35, 0.4])
    assert three_curve[-1]["w_good_ci_high"] == pytest.approx(three["w_good_ci_high"])
    assert {r["aggregation"] for r in curve} == {"softmax_tderror"} and len(curve) == 6
    by = {(r["group"], r["a"], r["b"]): r for r in pairs}
    assert set(by) == {("three", "average", "softmax_tderror"), ("one-scale", "average", "softmax_tderror")}
    t = by[("three", "average", "softmax_tderror")]
    assert (t["n"], t["mean_a"], t["mean_b"], t["mean_diff"]) == (2, 21.0, 25.0, -4.0)  # 12 - 15, 30 - 35
    assert t["ci_high"] - t["mean_diff"] == pytest.approx(12.7062 * 1.0, rel=1e-4)
    assert by[("one-scale", "average", "softmax_tderror")]["mean_diff"] == pytest.approx(1.0)
