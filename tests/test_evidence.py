"""The evidence studies' machinery: TD errors in both units in one study (the reward-scale control)."""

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

    from wqe.analysis.tables import export_table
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
        cols, regret = export_table(s, study, "regret")
        assert cols == ["mode", "average", "softmax_tderror", "softmax_tderror@env"]
        _, paired = export_table(s, study, "paired")
        assert {(r["a"], r["b"]) for r in paired} >= {("softmax_tderror", "softmax_tderror@env"),
                                                     ("average", "softmax_tderror@env")}
