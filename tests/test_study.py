"""Studies end to end: specs, sampling, a real tiny study on 2 workers, export, kill and resume."""

import csv
import io
import os
import signal
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np
import pytest
from sqlalchemy import func, select

from wqe.analysis.stats import mean_ci
from wqe.rl import checkpoint as ck
from wqe.store.engine import make_engine, sessions
from wqe.store.models import Ensemble, EpisodeReturn, Member, Run, TestPoint
from wqe.study.sampling import sample_ensembles
from wqe.study.spec import SpecError, expand, find_spec, parse_spec, shipped_spec_dirs

from helpers import SUBPROCESS_ENV, new_study, tiny_spec

ENV = SUBPROCESS_ENV


def cli(*args, cwd, timeout=600):
    return subprocess.run([sys.executable, "-m", "wqe.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env=ENV, timeout=timeout)


def db_url(tmp_path):
    return f"sqlite:///{tmp_path / 'wqe.db'}"


def recompute_final(url, window):
    """Final-performance cells recomputed straight from the stored test points (an independent path)."""
    Session = sessions(make_engine(url))
    cells = defaultdict(list)
    with Session() as s:
        for run in s.scalars(select(Run).where(Run.status == "done")):
            rets = [tp.ret for tp in s.scalars(select(TestPoint).where(TestPoint.run_id == run.id)
                                               .order_by(TestPoint.idx)) if tp.step > 0]
            cells[(run.env, run.group_name, run.aggregation, run.mode)].append(float(np.mean(rets[-window:])))
    return cells


def test_tiny_study_on_two_workers_exports_what_the_curves_say(tmp_path):
    (tmp_path / "tiny.toml").write_text(tiny_spec(runs=2, steps=300))
    url = db_url(tmp_path)
    out = cli("study", "create", "tiny.toml", "--no-estimate", "--db", url, cwd=tmp_path)
    assert out.returncode == 0 and "8 runs" in out.stdout, out.stderr
    out = cli("study", "run", "tiny", "--workers", "2", "--db", url, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    status = cli("study", "status", "tiny", "--json", "--db", url, cwd=tmp_path)
    import json

    runs = json.loads(status.stdout)["runs"]
    assert runs == {"total": 8, "pending": 0, "running": 0, "done": 8, "failed": 0, "pruned": 0}

    with sessions(make_engine(url))() as s:
        workers = set(s.scalars(select(Run.worker)))
        assert len(workers) == 2  # both pool processes trained runs
        # every run stored exactly its 3 episodes and 4 test points (step 0 plus one per episode)
        assert s.scalar(select(func.count()).select_from(EpisodeReturn)) == 8 * 3
        assert s.scalar(select(func.count()).select_from(TestPoint)) == 8 * 4
        stored = {r.id: r.performance for r in s.scalars(select(Run))}

    final_csv = cli("study", "export", "tiny", "--table", "final", "--out", "-", "--db", url, cwd=tmp_path)
    rows = list(csv.DictReader(io.StringIO(final_csv.stdout)))
    assert list(rows[0]) == ["env", "group", "aggregation", "mode", "n", "mean", "ci_low", "ci_high"]
    cells = recompute_final(url, window=2)
    assert len(rows) == len(cells) == 4
    for r in rows:
        vals = cells[(r["env"], r["group"], r["aggregation"], r["mode"])]
        est = mean_ci(vals)
        assert int(r["n"]) == 2
        assert float(r["mean"]) == pytest.approx(est.mean) and float(r["ci_low"]) == pytest.approx(est.ci_low)
    # the performance the worker stored equals the recomputation from the curves
    assert sorted(stored.values()) == pytest.approx(sorted(v for vs in cells.values() for v in vs))

    regret_csv = cli("study", "export", "tiny", "--table", "regret", "--out", str(tmp_path / "r.csv"),
                     "--db", url, cwd=tmp_path)
    assert regret_csv.returncode == 0
    reg = list(csv.DictReader(open(tmp_path / "r.csv")))
    stats = [f"{a}_{s}" for a in ("average", "softmax_tderror") for s in ("ci_low", "ci_high", "p_lowest")]
    assert [r["mode"] for r in reg] == ["online", "alternate"]
    assert list(reg[0]) == ["mode", "average", "softmax_tderror", *stats]
    for r in reg:
        a = np.mean(cells[("pendulum", "pair", "average", r["mode"])])
        b = np.mean(cells[("pendulum", "pair", "softmax_tderror", r["mode"])])
        # with two aggregations, Eq. 11 gives 1 to the worse and 0 to the better (0 each on a tie)
        exp_a, exp_b = (1.0, 0.0) if a < b else (0.0, 1.0) if b < a else (0.0, 0.0)
        assert float(r["average"]) == exp_a and float(r["softmax_tderror"]) == exp_b
        # one cell of two aggregations: every replicate's regrets are 0 and 1 (or 0 and 0), so are the bounds
        assert {float(r[c]) for c in stats if "_ci_" in c} <= {0.0, 1.0}
        assert float(r["average_p_lowest"]) + float(r["softmax_tderror_p_lowest"]) == pytest.approx(1.0)

    curves = list(csv.DictReader(io.StringIO(cli("study", "export", "tiny", "--table", "curves", "--out", "-",
                                                 "--db", url, cwd=tmp_path).stdout)))
    assert len(curves) == 8 * 3 + 8 * 4 and {c["kind"] for c in curves} == {"test", "train"}
    weights = list(csv.DictReader(io.StringIO(cli("study", "export", "tiny", "--table", "weights", "--out", "-",
                                                  "--db", url, cwd=tmp_path).stdout)))
    assert len(weights) == 8 * 4 * 2  # test points x members
    again = cli("study", "run", "tiny", "--db", url, cwd=tmp_path)
    assert again.returncode == 0 and "no pending runs" in again.stdout


def default_sigint():
    # A test launched in the background by a non-interactive shell inherits SIGINT as ignored (POSIX), and so
    # would the pool it starts; Ctrl-C must reach the pool whatever launched the test.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for(url, pred, timeout=240):
    Session = sessions(make_engine(url))
    t0 = time.time()
    while time.time() - t0 < timeout:
        with Session() as s:
            state = {st: n for st, n in s.execute(select(Run.status, func.count()).group_by(Run.status))}
            points = s.scalar(select(func.count()).select_from(EpisodeReturn))
        if pred(state, points):
            return state
        time.sleep(0.3)
    raise AssertionError(f"timed out waiting, state {state}")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_killed_pool_resumes_without_loss_or_double_count(tmp_path, sig):
    (tmp_path / "tiny.toml").write_text(tiny_spec(runs=1, steps=800))
    url = db_url(tmp_path)
    assert cli("study", "create", "tiny.toml", "--no-estimate", "--db", url, cwd=tmp_path).returncode == 0
    proc = subprocess.Popen([sys.executable, "-m", "wqe.cli", "study", "run", "tiny", "--workers", "2", "--db", url],
                            cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True, preexec_fn=default_sigint)
    # kill while runs are in flight with curve points already written
    _wait_for(url, lambda st, pts: st.get("running", 0) >= 1 and pts >= 3)
    os.killpg(proc.pid, sig)  # the whole pool: the parent and both workers
    proc.wait(timeout=60)
    folder = tmp_path / "wqe.db.checkpoints"
    if sig == signal.SIGINT:
        assert proc.returncode == 130, proc.stderr.read()
        with sessions(make_engine(url))() as s:  # Ctrl-C gives the runs back at once
            assert s.scalar(select(func.count()).select_from(Run).where(Run.status == "running")) == 0
        # ... after saving a checkpoint of each run it held, at the step it stopped in: nothing is lost.
        saved = {int(f.stem.split("-")[1]) for f in folder.rglob("run-*.ckpt")}
        assert saved and all(ck.header(f)["step"] > 0 for f in folder.rglob("run-*.ckpt"))
    out = cli("--log-level", "info", "study", "run", "tiny", "--workers", "2", "--db", url, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    if sig == signal.SIGINT:
        assert out.stderr.count("resumes from its checkpoint") == len(saved), out.stderr
    assert not list(folder.glob("*"))  # every run is done: no checkpoint is left
    with sessions(make_engine(url))() as s:
        assert s.scalar(select(func.count()).select_from(Run).where(Run.status == "done")) == 4, out.stdout
        for run in s.scalars(select(Run)):
            eps = s.scalars(select(EpisodeReturn.episode).where(EpisodeReturn.run_id == run.id)
                            .order_by(EpisodeReturn.episode)).all()
            idx = s.scalars(select(TestPoint.idx).where(TestPoint.run_id == run.id).order_by(TestPoint.idx)).all()
            assert eps == list(range(1, 9)) and idx == list(range(9)), run.id  # every point exactly once


BAD_SPECS = [
    ("unknown field", 'envs = ["pendulum"]\nbogus = 1\n', "unknown field 'bogus'"),
    ("wrong type", 'envs = ["pendulum"]\nruns = "many"\n', "field 'runs"),
    ("unknown env", 'envs = ["Walker"]\n', "unknown env 'Walker'"),
    ("unknown aggregation", 'envs = ["pendulum"]\naggregations = ["median"]\n', "unknown aggregation 'median'"),
    ("empty list", 'envs = []\n', "field 'envs'"),
    ("not toml", 'envs = [\n', "not valid TOML"),
    ("bad member", 'envs = ["pendulum"]\n[members]\nsource = "inline"\ngroups = { g = [{ tau = 5 }] }\n', "tau"),
    ("presets on swimmer", 'envs = ["swimmer"]\n[members]\nsource = "presets"\ngroups = ["3good"]\n',
     "has no preset groups"),
    ("a discrete task", 'envs = ["CartPole-v1"]\n[members]\nsource = "presets"\ngroups = ["paper-good"]\n',
     "has a Discrete action space"),
    ("an env module not allowed", 'env_modules = ["no_such_mod"]\nenvs = ["Mine-v0"]\n[members]\nsource = "presets"\n'
     'groups = ["paper-good"]\n', "--allow-env-modules"),
]
BASE = {"envs": None, "aggregations": 'aggregations = ["average"]\n', "modes": 'modes = ["online"]\n',
        "steps": "steps = 100\n", "members": '[members]\nsource = "presets"\ngroups = ["3good"]\n'}


def spec_text(body):
    text = body
    for key, line in BASE.items():
        if line and f"{key} =" not in body and not (key == "members" and "[members]" in body):
            text = line + text if key != "members" else text + line
    return text


@pytest.mark.parametrize("label,body,message", BAD_SPECS, ids=[b[0] for b in BAD_SPECS])
def test_malformed_spec_is_one_line_and_exit_2(tmp_path, label, body, message):
    (tmp_path / "bad.toml").write_text(spec_text(body))
    out = cli("study", "create", "bad.toml", "--db", db_url(tmp_path), cwd=tmp_path)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert message in out.stderr and "bad.toml" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr


def test_unknown_study_and_bad_db_url_are_one_line(tmp_path):
    out = cli("study", "status", "nope", "--db", db_url(tmp_path), cwd=tmp_path)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    out = cli("study", "list", "--db", "notadb://x", cwd=tmp_path)
    assert out.returncode == 2 and "bad database URL" in out.stderr and "Traceback" not in out.stderr
    out = cli("study", "list", "--db", "sqlite:////no/such/folder/x.db", cwd=tmp_path)
    assert out.returncode == 2 and "does not exist" in out.stderr


def test_same_spec_and_seed_give_same_ensembles():
    a, b = sample_ensembles(3, 8, "random", 7), sample_ensembles(3, 8, "random", 7)
    assert a == b and sample_ensembles(3, 8, "random", 8) != a
    assert sample_ensembles(2, 4, "sobol", 1) == sample_ensembles(2, 4, "sobol", 1)
    spec = parse_spec(find_spec("swimmer-random30").read_text())
    (e1, r1), (e2, _) = expand(spec), expand(spec)
    assert [e.members for e in e1] == [e.members for e in e2] and len(e1) == 30 and len(r1) == 60
    assert all(len(e.members) == 8 for e in e1) and len({tuple(e.members) for e in e1}) == 30


def test_same_spec_stored_twice_has_identical_members(tmp_path):
    url = db_url(tmp_path)
    for name in ("a", "b"):
        out = cli("study", "create", "swimmer-random30", "--name", name, "--steps", "1000", "--no-estimate", "--db", url,
                  cwd=tmp_path)
        assert out.returncode == 0, out.stderr
    with sessions(make_engine(url))() as s:
        by_study = defaultdict(list)
        for m in s.scalars(select(Member).order_by(Member.id)):
            by_study[m.ensemble.study.name].append(m.config)
        assert by_study["a"] == by_study["b"] and len(by_study["a"]) == 240
        assert {r.steps_total for r in s.scalars(select(Run))} == {1000}
    out = cli("study", "create", "swimmer-random30", "--name", "a", "--db", url, cwd=tmp_path)
    assert out.returncode == 2 and "already exists" in out.stderr


def test_shipped_specs_parse_and_expand():
    names = sorted(p.stem for p in shipped_spec_dirs()[0].glob("*.toml"))
    assert {"swimmer-random30", "pendulum-groups", "cartpole-groups", "halfcheetah-groups", "paper-regret",
            "quickstart"} <= set(names)
    sizes = {n: len(expand(parse_spec(find_spec(n).read_text(), n))[1]) for n in names}
    assert sizes["pendulum-groups"] == 4 * 4 * 2 * 30 + 30
    assert sizes["halfcheetah-groups"] == 4 * 4 * 2 * 10 + 10
    assert sizes["hopper-random"] == 20 * 2
    assert sizes["mixed-algos"] == 2 * 2 * 2 * 10
    assert sizes["paper-regret"] == sizes["pendulum-groups"] + sizes["cartpole-groups"] + sizes["halfcheetah-groups"]
    with pytest.raises(SpecError, match="no study spec 'nope'"):
        find_spec("nope")


def test_a_run_that_raises_is_recorded_failed_and_the_others_go_on(tmp_path):
    from wqe.study.worker import work

    url = db_url(tmp_path)
    study_id = new_study(url, tiny_spec(runs=1, steps=200), "tiny")
    Session = sessions(make_engine(url))
    with Session() as s:
        bad = s.scalars(select(Run).order_by(Run.id)).first()
        bad.config = {**bad.config, "env_options": {"no_such_option": 1}}  # the env constructor will raise
        s.commit()
        bad_id = bad.id
    assert work(url, [study_id]) == 4
    with Session() as s:
        runs = {r.id: r for r in s.scalars(select(Run))}
        assert runs[bad_id].status == "failed" and "TypeError" in runs[bad_id].error
        assert "\n" not in runs[bad_id].error
        assert [r.status for i, r in runs.items() if i != bad_id] == ["done"] * 3


def test_random_study_pools_ensembles_and_pairs_them():
    from wqe.analysis.tables import RunPerf, paired_table, pooled_random_rows

    perfs = [RunPerf(i, "swimmer", f"random-{k}", agg, "online", 0, 0, v)
             for i, (k, agg, v) in enumerate([(0, "average", 10.0), (1, "average", 30.0), (2, "average", 20.0),
                                              (0, "softmax_tderror", 12.0), (1, "softmax_tderror", 33.0),
                                              (2, "softmax_tderror", 24.0)])]
    pooled = {r["aggregation"]: r for r in pooled_random_rows(perfs, ["online"])}
    assert pooled["average"]["mean"] == 20.0 and pooled["average"]["n"] == 3 and pooled["average"]["group"] == "random"
    (pair,) = paired_table(perfs, ["softmax_tderror", "average"])
    assert pair["mean_diff"] == pytest.approx(3.0) and pair["n"] == 3  # differences 2, 3, 4
    assert pair["ci_low"] > 0  # paired: significant, although the unpaired intervals overlap widely


def _tiny_db(tmp_path, name, runs, steps):
    url = f"sqlite:///{tmp_path / name}"
    return url, new_study(url, tiny_spec(runs=runs, steps=steps), "tiny")


def test_claim_pack_takes_compatible_runs_of_one_ensemble_once(tmp_path):
    from wqe.study.queue import claim_pack

    url, _ = _tiny_db(tmp_path, "q.db", runs=3, steps=100)  # 2 aggregations x 2 modes x 3 seeds, one ensemble
    Session = sessions(make_engine(url))
    with Session() as s:
        odd = s.scalars(select(Run).order_by(Run.id.desc())).first()
        odd.config = {**odd.config, "steps": 200}  # another length: it cannot train in lockstep with the rest
        s.commit()
    taken = []
    with Session() as s:
        for size in (5, 5, 5, 5):
            taken.append([c.run_id for c in claim_pack(s, f"w{len(taken)}", None, size)])
            s.commit()  # the caller owns the transaction
    assert [len(t) for t in taken] == [5, 5, 1, 1]  # the odd run comes alone, after the 11 that pack together
    flat = [i for t in taken for i in t]
    assert len(set(flat)) == 12 and taken[3] == [odd.id]
    with Session() as s:
        assert claim_pack(s, "late", None, 5) == []
        runs = {r.id: r for r in s.scalars(select(Run))}
    for k, ids in enumerate(taken):
        assert {runs[i].worker for i in ids} == {f"w{k}"} and all(runs[i].status == "running" for i in ids)


def test_a_packed_study_stores_exactly_what_one_run_at_a_time_stores(tmp_path):
    from wqe.study.worker import work

    def series(url):
        with sessions(make_engine(url))() as s:
            key = {r.id: (r.aggregation, r.mode, r.seed) for r in s.scalars(select(Run))}
            eps = sorted((key[e.run_id], e.episode, e.ret) for e in s.scalars(select(EpisodeReturn)))
            tps = sorted((key[t.run_id], t.idx, t.ret, tuple(t.weights), tuple(t.choices))
                         for t in s.scalars(select(TestPoint)))
            perf = sorted((key[r.id], r.performance, r.status) for r in s.scalars(select(Run)))
        return eps, tps, perf

    one, sid1 = _tiny_db(tmp_path, "one.db", runs=2, steps=300)
    packed, sid2 = _tiny_db(tmp_path, "packed.db", runs=2, steps=300)
    assert work(one, [sid1], pack=1) == 8
    assert work(packed, [sid2], pack=8) == 8
    with sessions(make_engine(packed))() as s:
        assert len({r.started_at for r in s.scalars(select(Run))}) == 1  # all 8 runs were claimed as one pack
    a, b = series(one), series(packed)
    assert len(a[0]) == 8 * 3 and len(a[1]) == 8 * 4
    assert a == b


#: Three ensembles of two DDPG members that share no position's shape, all with smallest minibatch 8, and a
#: TD3 pair: the DDPG runs may pack across ensembles, the TD3 runs only with their own ensemble.
MIXED = """
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 1
steps = 300
test_interval = 1
metric_window = 2
[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8, observation_steps = 100, minibatch = 8, replay_steps = 8 }
[members.groups]
a = [{ learning_rate = 1e-3 }, { activation = "softmax", replay_steps = 32 }]
b = [{ hidden1 = 12 }, { learning_rate = 1e-3, hidden2 = 4, minibatch = 16 }]
c = [{ activation = "softmax", replay_steps = 32 }, { hidden1 = 12, replay_steps = 2 }]
td3 = [{ algo = "td3", hidden1 = 8, hidden2 = 8 }, { algo = "td3", hidden1 = 8, hidden2 = 8, minibatch = 8 }]
"""


def test_runs_of_different_ensembles_pack_together_and_store_what_they_store_alone(tmp_path):
    from wqe.study.queue import claim_pack
    from wqe.study.worker import work

    def series(url):
        with sessions(make_engine(url))() as s:
            ens = {e.id: e.group_name for e in s.scalars(select(Ensemble))}
            key = {r.id: (ens[r.ensemble_id], r.aggregation, r.seed) for r in s.scalars(select(Run))}
            tps = sorted((key[t.run_id], t.idx, t.ret, tuple(t.weights), tuple(t.choices))
                         for t in s.scalars(select(TestPoint)))
            perf = sorted((key[r.id], r.performance, r.status) for r in s.scalars(select(Run)))
        return tps, perf

    urls = {k: f"sqlite:///{tmp_path / k}.db" for k in ("claims", "one", "packed")}
    for k, url in urls.items():
        new_study(url, MIXED, k)
    with sessions(make_engine(urls["claims"]))() as s:
        ens = {e.id: e.group_name for e in s.scalars(select(Ensemble))}
        groups = {r.id: ens[r.ensemble_id] for r in s.scalars(select(Run))}
        s.rollback()  # a claim begins its own (immediate) transaction
        first = [groups[c.run_id] for c in claim_pack(s, "w0", None, 8)]
        s.commit()  # the caller owns the transaction: the next claim begins its own
        second = [groups[c.run_id] for c in claim_pack(s, "w1", None, 8)]
    assert sorted(first) == ["a", "a", "b", "b", "c", "c"]  # one ensemble's runs first, then the others
    assert second == ["td3", "td3"]  # TD3 members pack with their own ensemble only
    assert work(urls["one"], None, pack=1) == 8
    assert work(urls["packed"], None, pack=8) == 8
    a, b = series(urls["one"]), series(urls["packed"])
    assert len(a[0]) == 8 * 4 and all(status == "done" for *_, status in a[1])
    assert a == b


def test_a_lost_lease_stops_only_that_run_of_a_pack(tmp_path):
    from wqe.study.queue import claim_pack
    from wqe.study.worker import train_claimed

    url, _ = _tiny_db(tmp_path, "lease.db", runs=1, steps=200)
    Session = sessions(make_engine(url))
    with Session() as s:
        claims = claim_pack(s, "me", None, 4)
        assert len(claims) == 4
        stolen = s.get(Run, claims[0].run_id)
        stolen.worker, stolen.attempts = "other", stolen.attempts + 1  # reaped and claimed by another worker
        s.commit()
    train_claimed(Session, claims, "me")
    with Session() as s:
        runs = {r.id: r for r in s.scalars(select(Run))}
        assert runs[claims[0].run_id].status == "running" and runs[claims[0].run_id].worker == "other"
        assert s.scalar(select(func.count()).select_from(EpisodeReturn).where(
            EpisodeReturn.run_id == claims[0].run_id)) == 0  # nothing written into the other worker's run
        assert [runs[c.run_id].status for c in claims[1:]] == ["done"] * 3
