"""A spec's ``[factors]``: run settings crossed with the aggregations on common seeds, labelled everywhere."""

import math

import pytest

from helpers import new_study
from wqe.study.spec import SpecError, expand, parse_spec, validate_spec

FACTORS = """
description = "W's learning rate and the member epsilon as factors"
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online", "alternate"]
runs = 2
steps = 400
test_interval = 1
metric_window = 2

[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8, observation_steps = 100 }
[members.groups]
pair = [{ learning_rate = 1e-3, reward_scale = 0.1 }, { activation = "softmax", reward_scale = 1.0 }]

[factors]
weight_lr = [1e-4, 1e-3, 1e-2]
member_epsilon = [0, 0.05]
"""


def test_factors_expand_into_labelled_runs_on_common_seeds():
    from wqe.stored_spec import StoredSpec

    spec = parse_spec(FACTORS)
    # Counted by hand: average uses no W (weight_lr not crossed), and member_epsilon acts only online:
    # average online x2 epsilons + alternate x1 = 3 cells; softmax_tderror online 3 lrs x 2 epsilons + alternate 3.
    assert spec.aggregation_labels() == [
        "average", "average@member_epsilon=0.05",
        "softmax_tderror", "softmax_tderror@member_epsilon=0.05",
        "softmax_tderror@weight_lr=0.001", "softmax_tderror@weight_lr=0.001@member_epsilon=0.05",
        "softmax_tderror@weight_lr=0.01", "softmax_tderror@weight_lr=0.01@member_epsilon=0.05"]
    _, runs = expand(spec)
    assert len(runs) == (3 + 9) * 2
    cells = {(r.aggregation, r.mode) for r in runs}
    assert ("average@member_epsilon=0.05", "alternate") not in cells
    assert ("softmax_tderror@weight_lr=0.01", "alternate") in cells
    by = {(r.aggregation, r.mode, r.replicate): r for r in runs}
    c = by[("softmax_tderror@weight_lr=0.01@member_epsilon=0.05", "online", 1)].config
    assert (c["aggregation"], c["weight_lr"], c["member_epsilon"], c["td_units"]) == ("softmax_tderror", 0.01, 0.05,
                                                                                      "scaled")
    c = by[("average", "alternate", 0)].config
    assert (c["aggregation"], c["weight_lr"], c["member_epsilon"]) == ("average", 1e-4, 0.0)
    # Common random numbers: replicate r of every cell has one seed.
    for r in range(2):
        assert len({run.seed for run in runs if run.replicate == r}) == 1
    # The stored spec (every field dumped) reads back the same labels and validates to the same spec.
    dumped = spec.model_dump(mode="json")
    assert dumped["weight_lr"] == 1e-4 and dumped["member_epsilon"] == 0.0
    assert validate_spec(dumped, imports=False) == spec
    assert StoredSpec.from_dict(dumped).aggregation_labels() == spec.aggregation_labels()
    assert StoredSpec.from_dict(dumped).has_factors and not StoredSpec.from_dict(dumped).has_env_td


def test_a_td_units_factor_is_the_td_units_list():
    from test_evidence import BOTH_UNITS

    listed = parse_spec(BOTH_UNITS)
    factor = parse_spec(BOTH_UNITS.replace('td_units = ["scaled", "env"]', "") + '\n[factors]\ntd_units = ["scaled", "env"]\n')
    assert factor.aggregation_labels() == listed.aggregation_labels() == ["average", "softmax_tderror",
                                                                           "softmax_tderror@env"]
    assert [(r.aggregation, r.seed, r.config) for r in expand(factor)[1]] == \
        [(r.aggregation, r.seed, r.config) for r in expand(listed)[1]]
    # with the best single member: its runs train at the baseline ("scaled"), in both spellings
    best = 'best_single = true\n'
    member = '[members.best_single]\nlearning_rate = 1e-3\nreward_scale = 0.1\n'
    listed = parse_spec(best + BOTH_UNITS + member)
    factor = parse_spec(best + BOTH_UNITS.replace('td_units = ["scaled", "env"]', "") + member +
                        '\n[factors]\ntd_units = ["scaled", "env"]\n')
    runs = expand(listed)[1]
    assert [r.config["td_units"] for r in runs if r.aggregation == "best_single"] == ["scaled", "scaled"]
    assert [(r.aggregation, r.seed, r.config) for r in expand(factor)[1]] == [(r.aggregation, r.seed, r.config)
                                                                              for r in runs]
    both = parse_spec(BOTH_UNITS.replace('td_units = ["scaled", "env"]', "") +
                      '\n[factors]\nweight_lr = [1e-4, 1e-3]\ntd_units = ["scaled", "env"]\n')
    assert both.aggregation_labels() == ["average", "softmax_tderror", "softmax_tderror@env",
                                         "softmax_tderror@weight_lr=0.001", "softmax_tderror@weight_lr=0.001@env"]


@pytest.mark.parametrize("snippet, message", [
    ("[factors]\nlr = [1e-3]", "factors.lr: not a factor"),
    ("[factors]\nweight_lr = []", "non-empty list"),
    ("[factors]\nweight_lr = 1e-3", "valid list"),
    ("[factors]\nweight_lr = [1e-3, 0.001]", "each level once"),
    ("[factors]\nweight_lr = [0]", "above 0"),
    ("[factors]\nweight_lr = [nan]", "finite"),
    ("[factors]\nweight_lr = [true]", "finite number"),
    ("[factors]\nmember_epsilon = [0, 1.5]", "within"),
    ('[factors]\ntd_units = ["env", "scaled"]', "scaled\" first"),
    ('[factors]\ntd_units = ["kelvin"]', "not a TD unit"),
    ("weight_lr = 1e-3\n[factors]\nweight_lr = [1e-4, 1e-2]", "contradicts factors.weight_lr"),
])
def test_bad_factors_are_one_line_errors(snippet, message):
    head, _, table = snippet.rpartition("[factors]")
    text = head + FACTORS[:FACTORS.index("[factors]")] + "[factors]" + table + "\n"
    with pytest.raises(SpecError, match=message) as err:
        parse_spec(text)
    assert "\n" not in str(err.value)
    # the field equal to the first level is the same baseline, said twice: allowed
    assert parse_spec("weight_lr = 1e-4\n" + FACTORS).weight_lr == 1e-4


def test_a_factor_level_changes_its_runs_and_nothing_else(tmp_path):
    # weight_lr 1e-2 against the baseline 1e-4 in one study, and the same spec without factors in another: the
    # baseline's runs are the factor-free study's bit for bit (a factor adds runs, it changes none), the level's
    # W moves further from uniform (Adam's step is about the learning rate: docs/method.md), and every table,
    # the report and the dashboard carry the level's label.
    from fastapi.testclient import TestClient
    from sqlalchemy import select

    from wqe.analysis.exports import export_table
    from wqe.report import write_report
    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import Run, TestPoint
    from wqe.study.queue import get_study
    from wqe.study.worker import CheckpointSettings, work
    from wqe.web.app import create_app

    one = FACTORS.replace("member_epsilon = [0, 0.05]\n", "").replace("[1e-4, 1e-3, 1e-2]", "[1e-4, 1e-2]") \
        .replace('modes = ["online", "alternate"]', 'modes = ["online"]')
    plain = one[:one.index("[factors]")]
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    new_study(url, one, "f")
    new_study(url, plain, "p")
    work(url, pack=6, checkpoints=CheckpointSettings(None, 0.0))
    label = "softmax_tderror@weight_lr=0.01"
    with sessions(make_engine(url))() as s:
        runs = s.scalars(select(Run)).all()
        assert {r.status for r in runs} == {"done"} and len(runs) == 6 + 4
        trace = {}
        for r in runs:
            pts = s.scalars(select(TestPoint).where(TestPoint.run_id == r.id).order_by(TestPoint.idx)).all()
            trace[(r.study_id, r.aggregation, r.replicate)] = [(p.ret, p.weights) for p in pts]
        f, p = get_study(s, "f"), get_study(s, "p")
        for i in range(2):
            for agg in ("average", "softmax_tderror"):
                assert trace[(f.id, agg, i)] == trace[(p.id, agg, i)]
            assert trace[(f.id, label, i)] != trace[(f.id, "softmax_tderror", i)]

            def spread(agg):  # W = softmax(W_raw) (Eq. 8): the raw weights' difference at the last test
                w = trace[(f.id, agg, i)][-1][1]
                return abs(math.log(w[0] / w[1]))
            assert spread(label) > 10 * spread("softmax_tderror")
        _, final = export_table(s, f, "final")
        assert [r["aggregation"] for r in final] == ["average", "softmax_tderror", label]
        # the runs export: one row per run, whose performances recompute every final mean
        _, per_run = export_table(s, f, "runs")
        assert [r["run_id"] for r in per_run] == sorted(r.id for r in runs if r.study_id == f.id)
        for row in final:
            mine = [r["performance"] for r in per_run if r["aggregation"] == row["aggregation"]]
            assert len(mine) == row["n"] == 2 and sum(mine) / 2 == pytest.approx(row["mean"], rel=1e-12)
        assert {(r["replicate"], r["seed"]) for r in per_run} == {(0, 0), (1, 1)}
        _, paired = export_table(s, f, "paired")
        assert {(r["a"], r["b"]) for r in paired} == {("average", "softmax_tderror"), ("average", label),
                                                     ("softmax_tderror", label)}
        _, credit = export_table(s, f, "credit")
        assert {r["aggregation"] for r in credit} == {"softmax_tderror", label}
        _, regret = export_table(s, f, "regret")  # Eq. 11 over the spec's set, at the baseline
        assert regret == export_table(s, p, "regret")[1]
        files = write_report(s, f, tmp_path / "rep")
    index = (tmp_path / "rep" / "README.md").read_text()
    assert "weight_lr (weighted aggregations only): 0.0001 (baseline, unlabelled), 0.01 (@weight_lr=0.01)" in index
    assert any(x.name.startswith("fig5-weights-") and x.name.endswith("-pair-weight_lr_0.01.png") for x in files), \
        sorted(x.name for x in files)
    client = TestClient(create_app(url), base_url="http://localhost")
    detail = client.get("/api/studies/f").json()
    assert detail["aggregations"] == ["average", "softmax_tderror", label]
    assert detail["factors"] == {"weight_lr": [1e-4, 1e-2]} and "@weight_lr=0.01" in detail["factors_text"]
    assert client.get("/api/studies/p").json()["factors"] == {}
    curves = client.get("/api/studies/f/curves", params={"aggregation": label}).json()
    assert [(c["aggregation"], c["runs"]) for c in curves] == [(label, 2)]
    pairs = client.get("/api/studies/f/pairs", params={"a": "softmax_tderror", "b": label, "env": "pendulum",
                                                      "mode": "online"}).json()
    assert pairs["n"] == 2
    assert client.get("/api/studies/f/curves", params={"aggregation": "average;drop"}).status_code == 422


def test_a_label_names_its_level_exactly_and_run_config_refuses_a_stranger():
    from wqe.study.spec import run_config

    spec = parse_spec(FACTORS.replace("[1e-4, 1e-3, 1e-2]", "[1e-4, 1.23456789e-3, 1e-05]"))
    labels = spec.aggregation_labels()
    assert "softmax_tderror@weight_lr=0.00123456789" in labels and "softmax_tderror@weight_lr=1e-05" in labels
    cfg = run_config(spec, "pendulum", "softmax_tderror@weight_lr=0.00123456789", "online", 7)
    assert (cfg["weight_lr"], cfg["seed"]) == (1.23456789e-3, 7)
    assert run_config(spec, "pendulum", "best_single", "online", 0)["weight_lr"] == 1e-4
    for stranger, mode in (("average@member_epsilon=0.05", "alternate"), ("tderror", "online"),
                           ("softmax_tderror@weight_lr=0.5", "online")):
        with pytest.raises(ValueError, match="not a cell of this study"):
            run_config(spec, "pendulum", stranger, mode, 0)


def test_robust_has_no_row_for_a_level_a_mode_does_not_run():
    from wqe.analysis.runs import RunPerf
    from wqe.analysis.tables import summary_tables
    from wqe.stored_spec import StoredSpec

    spec = StoredSpec.from_dict(parse_spec(FACTORS).model_dump(mode="json"))
    perfs = [RunPerf(i, "pendulum", "pair", a, m, r, r, float(i)) for i, (a, m, r) in enumerate(
        (a, m, r) for m in ("online", "alternate") for a in spec.mode_labels(m) for r in range(2))]
    robust = summary_tables(spec, perfs, ("robust",))["robust"]
    assert [(r["mode"], r["aggregation"]) for r in robust] == \
        [("online", a) for a in spec.aggregation_labels()] + \
        [("alternate", a) for a in ("average", "softmax_tderror", "softmax_tderror@weight_lr=0.001",
                                     "softmax_tderror@weight_lr=0.01")]
    assert all(r["n"] == 2 for r in robust)


def test_factor_labels_fit_the_store():
    # runs.aggregation is 200 characters (schema 0006): the longest label of every factor at once fits, with room.
    from wqe.store.models import Run
    from wqe.vocab import AGGREGATION_MAX

    spec = parse_spec(FACTORS.replace("member_epsilon = [0, 0.05]", 'member_epsilon = [0, 0.05]\ntd_units = ["scaled", "env"]'))
    longest = max(spec.aggregation_labels(), key=len)
    assert longest == "softmax_tderror@weight_lr=0.001@member_epsilon=0.05@env"
    assert len(longest) < AGGREGATION_MAX == Run.__table__.c.aggregation.type.length


def test_schema_0006_and_0007_keep_every_stored_row_of_an_sqlite_study(tmp_path):
    # An SQLite store with a study, its runs and their test points goes down to 0005 and up again in place:
    # the declared type changes, runs.precision goes and comes back empty, no row is lost (a table rebuild
    # would have cascaded the drop of runs to its points). The rows are written at head (the models' schema),
    # then migrated down: the models can no longer write an old schema's rows.
    import sqlite3

    from alembic import command
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext
    from sqlalchemy import func, select

    from helpers import new_study, tiny_spec
    from wqe.store.engine import VERSION_TABLE, alembic_config, make_engine, sessions
    from wqe.store.models import Base, Run, TestPoint

    path = tmp_path / "old.db"
    url = f"sqlite:///{path}"
    study_id = new_study(url, tiny_spec(2, 100), "old")
    engine = make_engine(url)
    with sessions(engine)() as s:
        ids = s.scalars(select(Run.id).where(Run.study_id == study_id)).all()
        for i in ids:
            s.add(TestPoint(run_id=i, idx=0, step=0, episode=0, ret=-1.0, weights=[0.5, 0.5], choices=[1, 1],
                            mean_abs_td=[0.0, 0.0]))
        s.get(Run, ids[0]).precision = "bf16"
        s.commit()
    command.downgrade(alembic_config(engine), "0005")
    engine.dispose()
    con = sqlite3.connect(path)
    sql = con.execute("SELECT sql FROM sqlite_master WHERE name = 'runs'").fetchone()[0]
    assert "aggregation VARCHAR(50) NOT NULL" in sql and "precision" not in sql
    assert con.execute("SELECT count(*) FROM test_points").fetchone()[0] == len(ids) > 0
    con.close()
    command.upgrade(alembic_config(engine), "head")
    with sessions(engine)() as s:
        assert s.scalars(select(Run.id).where(Run.study_id == study_id)).all() == ids
        assert s.scalar(select(func.count()).select_from(TestPoint)) == len(ids) > 0
        assert s.scalars(select(Run.precision)).all() == [None] * len(ids)  # rows from before 0007: unknown
        run = s.get(Run, ids[0])
        run.aggregation = "softmax_tderror@weight_lr=0.001@member_epsilon=0.05@env"  # 55 characters
        s.commit()
    with engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True,
                                                                       "version_table": VERSION_TABLE}),
                                Base.metadata) == []
    engine.dispose()
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    assert "aggregation VARCHAR(200) NOT NULL" in con.execute(
        "SELECT sql FROM sqlite_master WHERE name = 'runs'").fetchone()[0]
    con.close()
