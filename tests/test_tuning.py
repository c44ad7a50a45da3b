"""Tuning studies: Optuna tuners against ensembles drawn from the same space, end to end on real workers.

The tables are checked against a recomputation here from the exported curves (an independent implementation
of the performance, best-so-far and t-interval), and Optuna's own records against wqe's."""

import csv
from datetime import timedelta
import io
import math
import os
import subprocess
import sys

import numpy as np
import optuna
import pytest
from scipy import stats as sps
from sqlalchemy import select, text, update

from helpers import new_study
from wqe.study.spec import SpecError, parse_spec

TINY_TUNING = """
kind = "tuning"
description = "tiny tuning"
envs = ["pendulum"]
aggregations = ["softmax_tderror", "average"]
modes = ["online"]
runs = 1
steps = {steps}
test_interval = 1
metric_window = 2

[members]
source = "random"
ensembles = 2
size = 2

[members.space]
hidden1 = [8, 16]
hidden2 = [8]
replay_steps = [8, 16]
minibatch = [16]
observation_steps = [100]
memory_size = [2000]
{space}

[tuning]
tuners = {tuners}
seeds = {seeds}
trials = {trials}
parallel = {parallel}
retrain = {retrain}
{extra}
"""


def tiny_tuning(steps=500, tuners='["tpe", "random+hyperband"]', seeds=2, trials=3, parallel=2, retrain=2, space="",
                extra=""):
    return TINY_TUNING.format(steps=steps, tuners=tuners, seeds=seeds, trials=trials, parallel=parallel,
                              retrain=retrain, space=space, extra=extra)


def _sessions(url):
    from wqe.store.engine import make_engine, sessions

    return sessions(make_engine(url))


def _export(url, study_name, table):
    from wqe.analysis.exports import export_table, write_csv
    from wqe.study.queue import get_study

    with _sessions(url)() as s:
        study = get_study(s, study_name)
        cols, rows = export_table(s, study, table)
    buf = io.StringIO()
    write_csv(buf, cols, rows)
    return list(csv.DictReader(io.StringIO(buf.getvalue())))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """The tiny tuning study, trained once by 2 worker processes in packs."""
    from wqe.study.pool import run_pool
    from wqe.study.worker import CheckpointSettings

    url = f"sqlite:///{tmp_path_factory.mktemp('tuning') / 'wqe.db'}"
    sid = new_study(url, tiny_tuning(), "tiny")
    run_pool(url, [sid], workers=2, pack=4, checkpoints=CheckpointSettings(None, 0.0))
    return url, sid


def _perf(returns_by_step, window=2):
    # The performance, written again here: the mean of the last `window` test returns after step 0.
    later = [r for step, r in returns_by_step if step > 0] or [r for _, r in returns_by_step]
    return float(np.mean(later[-window:]))


def _ci(x):
    x = np.asarray(x, dtype=float)
    if len(x) < 2:
        return x.mean(), math.nan, math.nan
    h = sps.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return x.mean(), x.mean() - h, x.mean() + h


def test_every_stream_asks_its_budget_and_optuna_agrees_with_the_store(tuned):
    from wqe.store.models import Member, Run, Tuner, TuningRun
    from wqe.study.tuning import optuna_storage

    url, sid = tuned
    store = optuna_storage(url)
    with _sessions(url)() as s:
        tuners = s.scalars(select(Tuner).where(Tuner.study_id == sid).order_by(Tuner.id)).all()
        assert [(t.tuner, t.seed) for t in tuners] == [("tpe", 0), ("tpe", 1), ("random+hyperband", 0),
                                                       ("random+hyperband", 1)]
        assert all(t.finished and t.lock_owner is None for t in tuners)
        assert not s.scalars(select(Run).where(Run.study_id == sid, Run.status.in_(["pending", "running"]))).all()
        for t in tuners:
            ours = {tr.number: (tr, run) for tr, run in s.execute(select(TuningRun, Run).join(
                Run, Run.id == TuningRun.run_id).where(TuningRun.tuner_id == t.id, TuningRun.role == "trial"))}
            theirs = optuna.load_study(study_name=t.optuna_study, storage=store).get_trials(deepcopy=False)
            assert sorted(ours) == [ft.number for ft in theirs] == [0, 1, 2]  # asked once each, budget exact
            for ft in theirs:
                tr, run = ours[ft.number]
                assert tr.optuna_trial_id == ft._trial_id
                assert {"COMPLETE": "complete", "PRUNED": "pruned", "FAIL": "failed"}[ft.state.name] == tr.state
                assert {"complete": "done", "pruned": "pruned", "failed": "failed"}[tr.state] == run.status
                if tr.state == "complete":
                    assert ft.value == tr.value == run.performance
                # The trial trained what Optuna sampled.
                member = s.scalars(select(Member).where(Member.ensemble_id == run.ensemble_id)).one()
                assert ft.params and all(tr.params[k] == v == member.config[k] for k, v in ft.params.items())
                if tr.state == "pruned":
                    assert 0 < tr.steps < run.steps_total and max(ft.intermediate_values) == tr.steps


def test_tuning_table_recomputed_from_the_stored_curves(tuned):
    url, sid = tuned
    curves = _export(url, "tiny", "curves")
    trials = _export(url, "tiny", "trials")
    tuning = _export(url, "tiny", "tuning")
    tests: dict[int, list] = {}
    for r in curves:
        if r["kind"] == "test":
            tests.setdefault(int(r["run_id"]), []).append((int(r["step"]), float(r["return"])))
    streams: dict[tuple, list] = {}
    retrains: dict[tuple, list] = {}
    for t in trials:
        run = int(t["run_id"])
        key = (t["tuner"], int(t["seed"]))
        if t["role"] == "retrain":
            retrains.setdefault(key, []).append(_perf(tests[run]))
            continue
        done = t["status"] == "done"
        steps = 500 if done else max(s for s, _ in tests[run])
        assert float(t["compute_seconds"]) > 0
        streams.setdefault(key, []).append((int(t["trial"]), _perf(tests[run]) if done else None, steps,
                                            float(t["compute_seconds"]) / 3600))
    # (tuner, k) -> [(best so far, env steps spent, compute hours spent)] over the seeds that have a best.
    expect: dict[tuple, list] = {}
    stream_rows = {(r["method"], int(r["seed"]), int(r["trials"])): r for r in tuning if r["kind"] == "stream"}
    for (tuner, seed), rows in streams.items():
        best, spent, hours = None, 0, 0.0
        for k, (_, value, steps, h) in enumerate(sorted(rows), start=1):
            spent, hours = spent + steps, hours + h
            best = value if best is None or (value is not None and value > best) else best
            row = stream_rows[(tuner, seed, k)]
            assert int(row["env_steps"]) == spent and float(row["compute_hours"]) == pytest.approx(hours, rel=1e-9)
            if best is not None:
                expect.setdefault((tuner, k), []).append((best, spent, hours))
    got = {(r["method"], int(r["trials"])): r for r in tuning if r["kind"] == "tuner"}
    assert set(got) == set(expect)
    for key, pts in expect.items():
        mean, lo, hi = _ci([b for b, _, _ in pts])
        row = got[key]
        assert int(row["n"]) == len(pts)
        assert float(row["mean"]) == pytest.approx(mean, rel=1e-12)
        assert float(row["env_steps"]) == pytest.approx(np.mean([s for _, s, _ in pts]), rel=1e-12)
        assert float(row["compute_hours"]) == pytest.approx(np.mean([h for _, _, h in pts]), rel=1e-9)
        if len(pts) > 1:
            assert (float(row["ci_low"]), float(row["ci_high"])) == pytest.approx((lo, hi), rel=1e-9)
    for tuner in ("tpe", "random+hyperband"):
        picks = [np.mean(v) for (t, _), v in sorted(retrains.items()) if t == tuner]
        row = next(r for r in tuning if r["kind"] == "retrain" and r["method"] == tuner)
        assert int(row["n"]) == len(picks) == 2 and float(row["mean"]) == pytest.approx(np.mean(picks), rel=1e-12)
    ens = {r["method"]: r for r in tuning if r["kind"] == "ensemble"}
    assert set(ens) == {"average", "softmax_tderror"} and all(int(r["n"]) == 2 for r in ens.values())
    assert all(float(r["env_steps"]) == 500 for r in ens.values())
    # At one ensemble run's cost, each tuner has spent the most trials whose mean cost fits in it.
    for kind, col, cost_of in (("equal_steps", 1, "env_steps"), ("equal_compute", 2, "compute_hours")):
        for r in (r for r in tuning if r["kind"] == kind):
            cost = float(ens[r["versus"]][cost_of])
            ks = sorted(k for (t, k) in expect if t == r["method"])
            fits = [k for k in ks if np.mean([p[col] for p in expect[(r["method"], k)]]) <= cost * (1 + 1e-9)]
            assert int(r["trials"]) == fits[-1]
            assert float(r["mean"]) == pytest.approx(np.mean([p[0] for p in expect[(r["method"], fits[-1])]]))
    assert {r["kind"] for r in tuning} >= {"equal_steps", "stream", "tuner", "retrain", "ensemble"}


def test_the_best_trial_is_retrained_on_fresh_seeds(tuned):
    from wqe.store.models import Member, Run, Tuner, TuningRun

    url, sid = tuned
    with _sessions(url)() as s:
        all_seeds = {r.group_name: set() for r in s.scalars(select(Run).where(Run.study_id == sid))}
        for r in s.scalars(select(Run).where(Run.study_id == sid)):
            all_seeds[r.group_name].add(r.seed)
        used_before = set().union(*(v for g, v in all_seeds.items() if not g.startswith("best-")))
        for t in s.scalars(select(Tuner).where(Tuner.study_id == sid)):
            rows = s.execute(select(TuningRun, Run).join(Run, Run.id == TuningRun.run_id).where(
                TuningRun.tuner_id == t.id)).all()
            trials = [(tr, r) for tr, r in rows if tr.role == "trial"]
            retrains = [(tr, r) for tr, r in rows if tr.role == "retrain"]
            complete = [(tr, r) for tr, r in trials if tr.state == "complete"]
            best_tr, best_run = max(complete, key=lambda x: (x[0].value, -x[0].number))
            assert len(retrains) == 2 and {tr.number for tr, _ in retrains} == {best_tr.number}
            seeds = [r.seed for _, r in retrains]
            assert len(set(seeds)) == 2 and not set(seeds) & used_before  # new seeds, none a trial or ensemble used
            assert best_run.seed not in seeds
            # The same member: the retrains run the best trial's ensemble.
            assert {r.ensemble_id for _, r in retrains} == {best_run.ensemble_id}
            m = s.scalars(select(Member).where(Member.ensemble_id == best_run.ensemble_id)).one()
            assert all(m.config[k] == v for k, v in best_tr.params.items())
            assert t.note.startswith(f"best trial {best_tr.number}:")


def test_a_trial_is_retried_after_its_worker_dies_and_told_once(tmp_path):
    from wqe.store.models import Run, Tuner, TuningRun
    from wqe.study import queue, tuning
    from wqe.study.lease import local_owner
    from wqe.study.worker import CheckpointSettings, work

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    sid = new_study(url, tiny_tuning(steps=300, tuners='["random"]', seeds=1, trials=3, parallel=1, retrain=1), "t")
    factory = _sessions(url)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    ghost = local_owner(dead.pid)  # a worker of this host whose process is gone
    with factory() as s:
        first = s.scalar(select(TuningRun.run_id).where(TuningRun.number == 0))
        s.execute(update(Run).where(Run.id != first).values(status="done", performance=-1.0))  # park the ensembles
        s.commit()
        c = queue.claim(s, ghost, [sid])
        s.commit()  # the caller owns the transaction
    assert c.run_id == first
    # Retried: the next worker reaps the dead one's trial and trains it.
    work(url, [sid], checkpoints=CheckpointSettings(None, 0.0))
    store = tuning.optuna_storage(url)
    with factory() as s:
        t = s.scalars(select(Tuner)).one()
        ft = optuna.load_study(study_name=t.optuna_study, storage=store).get_trials(deepcopy=False)
        run = s.get(Run, first)
        assert run.status == "done" and run.attempts == 2
        assert [x.state.name for x in ft] == ["COMPLETE"] * 3 and ft[0].value == run.performance
        # A crash after Optuna was told but before wqe recorded it: the next advance records it, told once.
        s.execute(update(TuningRun).where(TuningRun.run_id == first).values(state="running", value=None))
        s.commit()
    assert tuning.advance(factory, [sid]) == 0  # finished streams are left alone
    with factory() as s:
        s.execute(update(Tuner).values(finished=False))  # as if the crash came before the stream's end
        s.commit()
    assert tuning.advance(factory, [sid]) == 0  # nothing new to queue: the retrains exist already
    with factory() as s:
        tr = s.get(TuningRun, first)
        assert tr.state == "complete" and tr.value == s.get(Run, first).performance
        assert len(optuna.load_study(study_name=t.optuna_study, storage=store).get_trials()) == 3
        assert s.scalar(text("SELECT COUNT(*) FROM wqe_tuning_runs WHERE role = 'retrain'")) == 1
        assert s.scalars(select(Tuner)).one().finished
        # The database refuses a second run for one trial.
        from sqlalchemy.exc import IntegrityError

        s.add(TuningRun(run_id=s.scalar(select(Run.id).where(Run.group_name == "best-random")), tuner_id=t.id,
                        role="trial", number=0, state="running", params={}))
        with pytest.raises(IntegrityError):
            s.commit()


def test_a_trial_that_keeps_failing_is_told_failed_and_the_tuner_goes_on(tmp_path):
    from wqe.store.models import Run, Tuner, TuningRun
    from wqe.study import queue, tuning

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    sid = new_study(url, tiny_tuning(steps=300, tuners='["tpe"]', seeds=1, trials=3, parallel=1, retrain=1), "t")
    factory = _sessions(url)
    with factory() as s:
        first = s.scalar(select(TuningRun.run_id).where(TuningRun.number == 0))
        s.execute(update(Run).where(Run.id != first).values(status="done", performance=-1.0))
        s.commit()
        queue.claim(s, "elsewhere:1", [sid])
        queue.reap(s, max_attempts=1, now=queue.utcnow() + timedelta(seconds=queue.LEASE_SECONDS + 1))
        s.commit()  # the caller owns the transaction
        assert s.get(Run, first).status == "failed"
    assert tuning.advance(factory, [sid]) == 1  # told FAIL, and the next trial asked
    with factory() as s:
        t = s.scalars(select(Tuner)).one()
        ft = optuna.load_study(study_name=t.optuna_study, storage=tuning.optuna_storage(url)).get_trials()
        assert [x.state.name for x in ft] == ["FAIL", "RUNNING"]
        assert s.get(TuningRun, first).state == "failed"
        assert s.scalar(select(Run.status).join(TuningRun, TuningRun.run_id == Run.id).where(
            TuningRun.number == 1)) == "pending"


def test_diverging_members_are_told_failed_and_leave_no_best(tmp_path):
    from wqe.store.models import Run, Tuner
    from wqe.study import tuning
    from wqe.study.worker import CheckpointSettings, work

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    # Rewards scaled by 1e38 overflow float32: every critic's TD error is inf/NaN once it trains.
    spec = tiny_tuning(steps=400, tuners='["random"]', seeds=1, trials=2, parallel=2, retrain=1,
                       space="reward_scale = [1e38]")
    sid = new_study(url, spec, "t")
    work(url, [sid], pack=2, checkpoints=CheckpointSettings(None, 0.0))
    with _sessions(url)() as s:
        t = s.scalars(select(Tuner)).one()
        assert t.finished and t.note == "no trial completed: no best configuration to retrain"
        failed = s.scalars(select(Run).where(Run.group_name == "tune-random")).all()
        assert len(failed) == 2 and all(r.status == "failed" and "diverged" in r.error for r in failed)
        ft = optuna.load_study(study_name=t.optuna_study, storage=tuning.optuna_storage(url)).get_trials()
        assert [x.state.name for x in ft] == ["FAIL", "FAIL"]
    rows = _export(url, "t", "tuning")
    assert not [r for r in rows if r["kind"] == "tuner"]  # no best so far: nothing to average
    streams = [r for r in rows if r["kind"] == "stream"]
    assert [(r["trials"], r["n"], r["mean"], r["env_steps"]) for r in streams] == [("1", "0", "", "200"),
                                                                                  ("2", "0", "", "400")]


def test_trial_watch_prunes_inside_the_trainer():
    # A pruner that prunes at once: the run stops at its first test after step 0; Optuna holds the report.
    from wqe.rl.config import TrainConfig
    from wqe.rl.trainer import train
    from wqe.study.tuning import TrialWatch

    from helpers import small_member

    class Always(optuna.pruners.BasePruner):
        def prune(self, study, trial):
            return True

    url = "sqlite:///:memory:"
    store = optuna.storages.InMemoryStorage()
    study = optuna.create_study(storage=store, pruner=Always(), direction="maximize")
    trial = study.ask()
    watch = TrialWatch(url, study.study_name, trial._trial_id, 0, Always(), 2, 200)
    watch._trial = optuna.trial.Trial(study, trial._trial_id)

    class CB:
        stop_run = property(lambda self: watch.stop_run)

        def on_episode(self, rec):
            pass

        def on_test(self, p):
            watch.on_test(p)

    cfg = TrainConfig(env="pendulum", aggregation="softmax_tderror", mode="online", steps=600, seed=3, test_interval=1)
    res = train(cfg, [small_member()], device="cpu", callback=CB())
    assert res.pruned_at == 100 and res.steps == 100 and [t.step for t in res.tests] == [0, 100]
    assert res.error is None and study.trials[0].intermediate_values == {100: res.tests[-1].ret}


@pytest.mark.parametrize("head, tail, message", [
    ('kind = "tuning"\n', "", "needs a [tuning] table"),
    ("", '[tuning]\ntuners = ["tpe"]\ntrials = 2\n', 'needs kind = "tuning"'),
    ('kind = "tuning"\n', '[tuning]\ntuners = ["grid"]\ntrials = 2\n', "unknown tuner 'grid'"),
    ('kind = "tuning"\n', '[tuning]\ntuners = ["tpe+median"]\ntrials = 2\n', "unknown tuner 'tpe+median'"),
    ('kind = "tuning"\n', '[tuning]\ntuners = ["tpe"]\ntrials = 2\nseeds = 0\n', "seeds"),
])
def test_bad_tuning_specs_are_one_line_errors(head, tail, message):
    body = ('envs = ["pendulum"]\naggregations = ["average"]\nmodes = ["online"]\nsteps = 100\n'
            '[members]\nsource = "random"\nensembles = 1\nsize = 2\n')
    with pytest.raises(SpecError) as err:
        parse_spec(head + body + tail)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_tuning_needs_random_members_and_a_space_of_member_fields():
    inline = ('kind = "tuning"\nenvs = ["pendulum"]\naggregations = ["average"]\nmodes = ["online"]\nsteps = 100\n'
              '[members]\nsource = "inline"\ngroups = { a = [{}] }\n[tuning]\ntuners = ["tpe"]\ntrials = 2\n')
    with pytest.raises(SpecError, match='members.source must be "random"'):
        parse_spec(inline)
    with pytest.raises(SpecError, match="hidden1"):
        parse_spec(tiny_tuning(space='hidden1 = [0]').replace("hidden1 = [8, 16]\n", ""))
    with pytest.raises(SpecError, match="wings"):
        parse_spec(tiny_tuning(space='wings = [2]'))


def test_an_old_database_upgrades_beside_optuna(tmp_path):
    # Schema 0001/0002 kept its revision in Alembic's default table, which Optuna's storage also uses.
    from alembic import command

    from wqe.store.engine import VERSION_TABLE, alembic_config, check_schema, current_revision, make_engine, upgrade

    url = f"sqlite:///{tmp_path / 'old.db'}"
    engine = make_engine(url)
    cfg = alembic_config(engine)
    cfg.attributes["version_table"] = "alembic_version"
    command.upgrade(cfg, "0002")
    assert current_revision(engine) == "0002"
    upgrade(engine)
    check_schema(engine)
    optuna.create_study(storage=url, study_name="theirs")  # Optuna's tables beside wqe's
    from sqlalchemy import inspect

    names = set(inspect(engine).get_table_names())
    assert {VERSION_TABLE, "alembic_version", "wqe_studies", "studies", "trials"} <= names
    check_schema(engine)


def test_copying_a_tuning_study_takes_its_optuna_studies(tuned, tmp_path):
    from wqe.store.engine import make_engine, sessions, upgrade
    from wqe.study.transfer import copy_study
    from wqe.study.tuning import optuna_storage

    url, _ = tuned
    dest = f"sqlite:///{tmp_path / 'copy.db'}"
    upgrade(make_engine(dest))
    with _sessions(url)() as a, sessions(make_engine(dest))() as b:
        report = copy_study(a, b, "tiny")
    assert report.counts["tuners"] == 4 and report.counts["tuning_runs"] > 12
    for table in ("tuning", "trials"):
        assert _export(dest, "tiny", table) == _export(url, "tiny", table)
    for name in ("tiny/tpe/seed-0", "tiny/random+hyperband/seed-1"):
        ours, theirs = (optuna.load_study(study_name=name, storage=optuna_storage(u)).trials for u in (url, dest))
        assert [(t.number, t.state, t.value, t.params, t.intermediate_values) for t in ours] == \
            [(t.number, t.state, t.value, t.params, t.intermediate_values) for t in theirs]


def test_a_tuning_study_name_never_reuses_optuna_studies(tmp_path):
    from wqe.study.queue import QueueError

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    optuna.create_study(storage=url, study_name="t/tpe/seed-0")
    with pytest.raises(QueueError, match="already holds the Optuna study 't/tpe/seed-0'"):
        new_study(url, tiny_tuning(tuners='["tpe"]', seeds=1), "t")
    from wqe.store.models import Study

    with _sessions(url)() as s:
        assert s.scalars(select(Study)).all() == []  # nothing half-created
    assert os.path.exists(tmp_path / "wqe.db")


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_the_migrations_build_the_models_schema(backend, tmp_path, request):
    # A fresh database gets the models' schema directly (engine.upgrade); an old one gets there by the
    # migrations: both must be the same schema.
    from alembic import command
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from wqe.store.engine import VERSION_TABLE, alembic_config, make_engine
    from wqe.store.models import Base

    url = f"sqlite:///{tmp_path / 'm.db'}" if backend == "sqlite" else request.getfixturevalue("pg_url")
    engine = make_engine(url)
    command.upgrade(alembic_config(engine), "head")
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True, "version_table": VERSION_TABLE}), Base.metadata)
    assert diff == []


def test_the_dashboard_serves_the_tuning_tables_and_draws_them(tuned, tmp_path):
    from fastapi.testclient import TestClient

    from test_web import CHROMIUM, serve
    from wqe.web.app import create_app

    url, _ = tuned
    api = TestClient(create_app(url), base_url="http://localhost").get("/api/studies/tiny/tuning").json()
    assert api["columns"][:3] == ["env", "kind", "method"]
    as_csv = _export(url, "tiny", "tuning")
    assert len(api["rows"]) == len(as_csv) and len(api["trials"]) == len(_export(url, "tiny", "trials"))
    for got, want in zip(api["rows"], as_csv):
        assert got["kind"] == want["kind"] and got["method"] == want["method"]
        assert (got["mean"] is None and want["mean"] == "") or got["mean"] == pytest.approx(float(want["mean"]))
    summary = TestClient(create_app(url), base_url="http://localhost").get("/api/studies/tiny").json()["summary"]
    assert summary["kind"] == "tuning" and [t["finished"] for t in summary["tuners"]] == [2, 2]
    if not os.path.exists(CHROMIUM):
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is required under CI")
        pytest.skip("Debian's chromium is not installed")
    from playwright.sync_api import sync_playwright

    with serve(url) as base, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page(viewport={"width": 1400, "height": 2400})
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(f"{base}/studies/tiny")
        # Per tuner: a CI band, the best-so-far line and the retrained pick; per aggregation: band and marker.
        page.wait_for_function("() => document.querySelectorAll('#tuning-plot .scatterlayer .trace').length == 10")
        assert page.locator("#tuning-section").is_visible()
        assert page.locator("#trials tbody tr").count() == len(api["trials"])
        page.locator("#trials").evaluate("e => { e.closest('details').open = true; }")
        page.select_option("#trials-tuner", "tpe")
        assert page.locator("#trials tbody tr").count() == sum(t["tuner"] == "tpe" for t in api["trials"])
        page.select_option("#tuning-x", "compute_hours")
        page.wait_for_function("() => document.querySelector('#tuning-plot .xtitle').textContent.includes('compute')")
        browser.close()
    assert errors == []


def test_pruned_trials_stop_early_are_stored_pruned_and_told_pruned(tmp_path, monkeypatch):
    # A pruner that always prunes, in the worker and in the tuner: every trial stops at its first test after
    # step 0, is stored as pruned with the steps it trained, and Optuna holds it PRUNED with that report.
    from wqe.store.models import Run, TestPoint, Tuner, TuningRun
    from wqe.study.tuning import adapter as tuning
    from wqe.study.worker import CheckpointSettings, work

    class Always(optuna.pruners.BasePruner):
        def prune(self, study, trial):
            return True

    real = tuning.make_pruner
    monkeypatch.setattr(tuning, "make_pruner", lambda t, spec: Always() if "+" in t else real(t, spec))
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    sid = new_study(url, tiny_tuning(steps=400, tuners='["random+hyperband"]', seeds=1, trials=2, parallel=1,
                                     retrain=1), "p")
    work(url, [sid], pack=4, checkpoints=CheckpointSettings(None, 0.0))
    with _sessions(url)() as s:
        t = s.scalars(select(Tuner)).one()
        rows = s.execute(select(TuningRun, Run).join(Run, Run.id == TuningRun.run_id).order_by(TuningRun.number)).all()
        assert [(tr.state, tr.steps, r.status, r.progress_step) for tr, r in rows] == [("pruned", 100, "pruned", 100)] * 2
        for _, r in rows:
            assert [p.step for p in s.scalars(select(TestPoint).where(TestPoint.run_id == r.id))] == [0, 100]
        ft = optuna.load_study(study_name=t.optuna_study, storage=tuning.optuna_storage(url)).get_trials()
        assert [(x.state.name, list(x.intermediate_values)) for x in ft] == [("PRUNED", [100])] * 2
        assert t.finished and t.note.startswith("no trial completed")
    streams = [r for r in _export(url, "p", "tuning") if r["kind"] == "stream"]
    assert [(r["trials"], r["env_steps"]) for r in streams] == [("1", "100"), ("2", "200")]
    # the runs export gives a pruned trial's length as the steps it trained (100), not the 400 it was to train
    trials = [r for r in _export(url, "p", "runs") if r["status"] == "pruned"]
    assert [(r["steps"], r["performance"]) for r in trials] == [("100", "")] * 2


def test_a_tuning_study_on_postgresql_beside_optuna(pg_url):
    # The same machinery on PostgreSQL: wqe's and Optuna's tables in one database, 2 workers, records agree.
    from wqe.store.models import Run, Tuner, TuningRun
    from wqe.study.tuning import optuna_storage
    from wqe.study.pool import run_pool
    from wqe.study.worker import CheckpointSettings

    sid = new_study(pg_url, tiny_tuning(steps=300, tuners='["tpe+successive_halving"]', seeds=2, trials=2, retrain=1),
                    "pg")
    run_pool(pg_url, [sid], workers=2, pack=4, checkpoints=CheckpointSettings(None, 0.0))
    with _sessions(pg_url)() as s:
        tuners = s.scalars(select(Tuner).where(Tuner.study_id == sid)).all()
        assert len(tuners) == 2 and all(t.finished for t in tuners)
        for t in tuners:
            ours = {tr.number: tr for tr in s.scalars(select(TuningRun).where(TuningRun.tuner_id == t.id,
                                                                               TuningRun.role == "trial"))}
            theirs = optuna.load_study(study_name=t.optuna_study, storage=optuna_storage(pg_url)).trials
            assert sorted(ours) == [ft.number for ft in theirs] == [0, 1]
            assert all(ours[ft.number].state == {"COMPLETE": "complete", "PRUNED": "pruned", "FAIL": "failed"}[
                ft.state.name] for ft in theirs)
        assert not s.scalars(select(Run).where(Run.study_id == sid, Run.status.in_(["pending", "running"]))).all()
    assert [r["kind"] for r in _export(pg_url, "pg", "tuning")].count("retrain") == 1
