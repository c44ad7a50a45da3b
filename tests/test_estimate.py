"""``platform study estimate``: the arithmetic against hand-worked numbers, the simulated queue against the real
one, the pilot writing nothing, the recorded estimate on the dashboard, and the estimate against a real run."""

import json
import resource
import subprocess
import sys

import pytest
from sqlalchemy import inspect, select, text, update
from typer.testing import CliRunner

from helpers import SUBPROCESS_ENV, new_study, tiny_spec
from test_web import needs_chromium
from wqe.study.estimate import model as M  # noqa: N812

#: 4 random 2-member DDPG ensembles drawn from a tiny space: runs of different ensembles pack together when their
#: smallest minibatch agrees (the queue's cross-ensemble rule), and not otherwise.
RANDOM = """
description = "random"
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online", "alternate"]
runs = 2
steps = 300
test_interval = 1
metric_window = 2

[members]
source = "random"
ensembles = 4
size = 2
[members.space]
hidden1 = [8, 16]
hidden2 = [8]
minibatch = [16, 32]
replay_steps = [16]
observation_steps = [100]
memory_size = [2000]
"""


def cli(*args):
    """``platform ARGS`` in this process: (exit code, stdout, stderr)."""
    from wqe.cli import app

    res = CliRunner().invoke(app, list(args))
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    return res.exit_code, res.stdout, res.stderr


def one_line_error(code, err):
    assert code == 2 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def dump(url):
    """Every row of every table (Optuna's and the schema version's included), in a fixed order."""
    from wqe.store.engine import make_engine

    engine = make_engine(url)
    out = {}
    with engine.connect() as c:
        for table in sorted(inspect(engine).get_table_names()):
            rows = c.execute(text(f'SELECT * FROM "{table}"')).all()
            out[table] = sorted(map(repr, rows))
    engine.dispose()
    return out


# ---------------------------------------------------------------------------------------- the arithmetic
def test_the_schedule_hands_packs_to_whichever_worker_is_free_first():
    # [5, 3, 3, 1] on 2 workers: w0 takes 5, w1 takes 3 and at t=3 the next 3 (ends 6), w0 at t=5 the 1 (ends 6).
    assert M.greedy_makespan([5, 3, 3, 1], 2) == 6
    # the longest pack last, its tail counts: w0 takes 1, w1 3; w0 at t=1 the next 3 (to 4); w1 at t=3 the 5 (to 8)
    assert M.greedy_makespan([1, 3, 3, 5], 2) == 8
    assert M.greedy_makespan([5, 3, 3, 1], 1) == 12
    assert M.greedy_makespan([5, 3, 3, 1], 8) == 5
    assert M.greedy_makespan([], 3) == 0
    slots = M.simulate(M.FixedPacks([(0,), (1,), (2,), (3,)]), 2, lambda p: [5, 3, 3, 1][p[0]])
    assert [(s.pack[0], s.worker, s.start, s.end) for s in slots] == [(0, 0, 0, 5), (1, 1, 0, 3), (2, 1, 3, 6),
                                                                        (3, 0, 5, 6)]
    with pytest.raises(ValueError):
        M.greedy_makespan([1], 0)


def test_a_pack_is_its_startup_observation_training_and_tests():
    m = M.PackMeasure(runs=4, startup_s=2.0, obs_step_s=0.001, train_step_s=0.01, test_episode_s=0.05,
                      episode_steps=100.0, base_bytes=0, state_bytes=0)
    # 1000 steps, 100 of them random: 2 + 100 * 0.001 + 900 * 0.01 = 11.1 s, and 10 episodes at a test every 2:
    # 5 tests of 4 runs at 0.05 s = 1 s.
    plan = M.PackPlan(runs=4, steps=1000, observation_steps=100, test_interval=2, test_steps=None, replay_rows=1000,
                      row_bytes=32)
    assert M.pack_seconds(m, plan) == pytest.approx(12.1)
    # a test every 300 steps: steps 300, 600, 900 -> 3 tests per run
    assert M.tests_per_run(1000, 2, 300, 100.0) == 3
    assert M.tests_per_run(1000, 3, None, 100.0) == 3  # 10 episodes, a test every 3
    # a run shorter than its observation phase never trains: 2 + 50 * 0.001 s, and no episode has ended
    short = M.PackPlan(runs=4, steps=50, observation_steps=100, test_interval=1, test_steps=None, replay_rows=50,
                       row_bytes=32)
    assert M.pack_seconds(m, short) == pytest.approx(2.05)
    # a stand-in for a pack twice the size: per-step and startup costs doubled, per-run costs kept
    big = M.scaled(m, 8)
    assert (big.startup_s, big.train_step_s, big.test_episode_s) == pytest.approx((4.0, 0.02, 0.05))


def test_a_full_buffer_is_sized_without_allocating_it():
    from wqe.rl.replay import ReplayBuffer, replay_bytes

    # obs 3, act 1: obs + next_obs + act + reward + not-done = 9 float32 per transition, 36 bytes
    assert replay_bytes(1000, 3, 1, runs=2) == 2 * 1000 * 36
    assert replay_bytes(500, 17, 6, runs=3) == ReplayBuffer(500, 17, 6, runs=3).nbytes()


def test_the_peak_counts_what_packs_hold_at_once():
    slots = [M.Slot((1,), 0, 0.0, 10.0), M.Slot((2,), 1, 0.0, 4.0), M.Slot((3,), 1, 4.0, 9.0)]
    # files from 2 s after a pack starts: pack 1 holds 5 from 2 to 10, pack 2 holds 3 from 2 to 4, pack 3 holds 3
    # from 6 to 9: at most 5 + 3 = 8 at once
    assert M.peak_concurrent(slots, lambda s: (2.0, {1: 5, 2: 3, 3: 3}[s.pack[0]])) == 8
    # files from 5 s on: pack 2 (4 s) and pack 3 (5 s) end before they write any; pack 1 holds 5 from 5 to 10
    assert M.peak_concurrent(slots, lambda s: (5.0, {1: 5, 2: 3, 3: 3}[s.pack[0]])) == 5


def test_a_tuning_stream_asks_its_next_batch_when_the_last_has_ended():
    # One stream: 4 trials in batches of 2, then 1 retrain; every pack 1 s, packs of 1.
    made = []

    def trial(n):
        made.append(("trial", n))
        return M.QueuedRun(100 + n, 100 + n, {"n": n}, ())

    def retrain(r):
        made.append(("retrain", r))
        return M.QueuedRun(200 + r, 100, {"r": r}, ())

    def stream():
        return M.Stream(trials=4, parallel=2, retrain=1, asked=0, in_flight=set(), finished=False, new_trial=trial,
                        new_retrain=retrain)

    for workers, want in ((1, 5.0), (2, 3.0)):
        made.clear()
        # packs of 1: the queue's rule takes the oldest pending run alone (no pack key needed)
        slots = M.simulate(M.TuningQueue([], 1, [stream()]), workers, lambda p: 1.0)
        # 1 worker: trials 0 and 1 (to t=2), then 2 and 3 (to t=4), then the retrain; 2 workers: a batch per second
        assert M.makespan(slots) == want
        assert made == [("trial", 0), ("trial", 1), ("trial", 2), ("trial", 3), ("retrain", 0)]
        assert [s.pack for s in slots] == [(100,), (101,), (102,), (103,), (200,)]


# ------------------------------------------------------------------------------------ the queue's packs
@pytest.mark.parametrize("size", [3, 5])
def test_the_simulated_queue_forms_the_packs_the_real_queue_claims(tmp_path, size):
    from wqe.store.engine import make_engine, sessions
    from wqe.study import queue
    from wqe.study.estimate.load import load_plan

    url = f"sqlite:///{tmp_path / 'q.db'}"
    study_id = new_study(url, RANDOM, "r")
    factory = sessions(make_engine(url))
    with factory() as s:
        plan = load_plan(s, "r", workers=1, pack=size)
    simulated = []
    q = M.RunQueue(plan.runs, size)
    while (p := q.next_pack()) is not None:
        simulated.append(list(p))
    claimed = []
    with factory() as s:
        while claims := queue.claim_pack(s, "w", [study_id], size):
            s.commit()
            claimed.append([c.run_id for c in claims])
    assert simulated == claimed
    assert sum(map(len, claimed)) == 32
    # the cross-ensemble rule was exercised: some pack holds runs of two ensembles
    ens = {r.id: r.ensemble_id for r in plan.runs}
    assert any(len({ens[i] for i in p}) > 1 for p in claimed)


#: The tuning study of the tests below: created once (the estimate writes nothing, so they can share it).
TUNING = dict(steps=200, tuners='["tpe", "random"]', trials=3, parallel=2)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    from test_tuning import tiny_tuning

    url = f"sqlite:///{tmp_path_factory.mktemp('tuned') / 't.db'}"
    new_study(url, tiny_tuning(**TUNING), "t")
    return url


def test_the_stand_in_trials_are_what_the_random_tuner_and_tpes_startup_ask(tuned):
    from test_tuning import tiny_tuning
    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import Tuner, TuningRun
    from wqe.study import seeds, tuning
    from wqe.study.estimate.load import load_plan
    from wqe.study.spec import parse_spec
    from wqe.study.tuning.adapter import first_draw

    url = tuned
    spec = parse_spec(tiny_tuning(**TUNING))
    constants, varying = tuning.space_of(spec)
    with sessions(make_engine(url))() as s:
        streams = s.scalars(select(Tuner).order_by(Tuner.id)).all()
        for ix, t in enumerate(streams):
            for tr in s.scalars(select(TuningRun).where(TuningRun.tuner_id == t.id)):
                assert tr.params == {**constants, **first_draw(seeds.ask_seed(spec.seed, ix, tr.number), varying)}
        plan = load_plan(s, "t", workers=2, pack=8)
    # each stream's next trial stands in its own draw; 2 ensembles x 2 aggregations are pending with 4 streams'
    # first batches of 2
    assert len(plan.runs) == 4 + 4 * 2 and len(plan.streams) == 4
    nxt = plan.streams[1].new_trial(2)
    assert nxt.members[0].model_dump(include=set(varying)) == first_draw(seeds.ask_seed(spec.seed, 1, 2), varying)


# --------------------------------------------------------------------------------------- the command
@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_the_estimate_writes_nothing_and_prints_the_four_numbers(backend, tmp_path, request):
    url = f"sqlite:///{tmp_path / 'e.db'}" if backend == "sqlite" else request.getfixturevalue("pg_url")
    new_study(url, tiny_spec(runs=2, steps=200), "tiny")
    before = dump(url)
    code, out, err = cli("study", "estimate", "tiny", "--json", "--workers", "2", "--pilot-seconds", "0.5",
                         "--checkpoint-every", "1", "--db", url)
    assert code == 0, err
    est = json.loads(out)
    assert set(est) == {"cpu_hours", "wall_seconds", "peak_memory_mb", "checkpoint_mb", "machine"}
    assert est["cpu_hours"] > 0 and est["wall_seconds"] > 0 and est["peak_memory_mb"] > 0
    # 8 runs in 2 packs of 4 of one shape on 2 workers, after the command's and the workers' start (s each): the
    # wall time is 2 s + one pack's, the CPU time 3 s + two packs'
    assert est["cpu_hours"] * 3600 > est["wall_seconds"] > est["cpu_hours"] * 3600 / 2
    assert est["checkpoint_mb"] >= 0
    assert dump(url) == before
    assert not list(tmp_path.glob("*.checkpoints"))  # no checkpoint folder (the default one is beside the file)
    if backend == "sqlite":
        from wqe.store.engine import make_engine, sessions
        from wqe.study.estimate.estimator import estimate_study

        e = estimate_study(sessions(make_engine(url)), "tiny", 2, pilot_seconds=0.5)
        # 2 packs of 4 of one shape (p s each) on 2 workers, after the command's start and then its workers'
        # (s each): the wall time is 2 s + p, the CPU time 3 s + 2 p
        assert (e.packs, e.shapes, e.pack) == (2, 1, 4)
        assert e.wall_seconds == pytest.approx((e.cpu_hours * 3600 + e.worker_start_s) / 2, rel=1e-9)
        assert e.longest_pack_s == pytest.approx(e.wall_seconds - 2 * e.worker_start_s, rel=1e-9)
        assert dump(url) == before


def test_a_tuning_study_is_estimated_with_its_trials_to_come(tuned):
    url = tuned
    before = dump(url)
    code, out, err = cli("study", "estimate", "t", "--workers", "2", "--pilot-seconds", "0.3", "--db", url)
    assert code == 0, err
    # 2 ensembles x 2 aggregations, 2 tuners x 2 seeds x 3 trials, and 2 retrains of each of the 4 streams' best
    assert "24 runs left" in out and "CPU-hours" in out and "on 2 workers" in out, out
    assert dump(url) == before


def test_bad_input_is_one_line(tmp_path):
    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import Member, Run

    url = f"sqlite:///{tmp_path / 'b.db'}"
    new_study(url, tiny_spec(runs=1, steps=200), "tiny")
    assert "no study 'nope'" in one_line_error(*cli("study", "estimate", "nope", "--db", url)[::2])
    assert "--workers" in one_line_error(*cli("study", "estimate", "tiny", "--workers", "0", "--db", url)[::2])
    assert "--pilot-seconds" in one_line_error(*cli("study", "estimate", "tiny", "--pilot-seconds", "0",
                                                    "--db", url)[::2])
    factory = sessions(make_engine(url))
    with factory() as s:  # a stored member this wqe cannot construct
        member_id, config = s.execute(select(Member.id, Member.config)).first()
        s.execute(update(Member).where(Member.id == member_id).values(config={**config, "hidden1": -3}))
        s.commit()
    line = one_line_error(*cli("study", "estimate", "tiny", "--db", url)[::2])
    assert "cannot be constructed" in line and "hidden1" in line
    with factory() as s:
        s.execute(update(Member).where(Member.id == member_id).values(config=config))
        run_config = s.scalar(select(Run.config))
        s.execute(update(Run).values(config={**run_config, "env": "NoSuchTask-v0"}))
        s.commit()
    assert "unknown env 'NoSuchTask-v0'" in one_line_error(*cli("study", "estimate", "tiny", "--db", url)[::2])


def test_an_estimate_that_fails_leaves_create_done(tmp_path, monkeypatch):
    # The estimate runs after the study is stored: whatever it raises (a pilot's subprocess timing out, a full
    # disk), create exits 0 with a one-line note, so `create && run` goes on.
    import subprocess

    from wqe.study.estimate import estimator

    def boom(*a, **k):
        raise subprocess.TimeoutExpired(["python", "-c", "start"], 600)

    monkeypatch.setattr(estimator, "estimate_study", boom)
    spec = tmp_path / "tiny.toml"
    spec.write_text(tiny_spec(runs=1, steps=200))
    url = f"sqlite:///{tmp_path / 'f.db'}"
    code, out, err = cli("study", "create", str(spec), "--db", url)
    assert code == 0 and "created study 'tiny'" in out, err
    notes = [ln for ln in err.splitlines() if ln.startswith("note: no estimate: TimeoutExpired")]
    assert len(notes) == 1 and "Traceback" not in err, err


def test_create_prints_and_records_its_estimate_and_the_dashboard_shows_it(tmp_path):
    from fastapi.testclient import TestClient

    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import StudyEstimate
    from wqe.web.app import create_app

    spec = tmp_path / "tiny.toml"
    spec.write_text(tiny_spec(runs=1, steps=200))
    url = f"sqlite:///{tmp_path / 'c.db'}"
    code, out, err = cli("study", "create", str(spec), "--db", url)
    assert code == 0, err
    line = out.strip().splitlines()[-1]
    assert line.startswith("estimate: ") and "CPU-hours" in line
    code, out, err = cli("study", "create", str(spec), "--name", "quiet", "--no-estimate", "--db", url)
    assert code == 0 and "estimate" not in out, out
    with sessions(make_engine(url))() as s:
        rows = s.scalars(select(StudyEstimate)).all()
        assert len(rows) == 1 and rows[0].study_id == 1 and rows[0].workers >= 1 and rows[0].cpu_hours > 0
        row = rows[0]
    assert f"{row.cpu_hours:.3g} CPU-hours" in line
    client = TestClient(create_app(url), base_url="http://localhost")
    shown = client.get("/api/studies/tiny").json()["estimate"]
    assert shown["cpu_hours"] == pytest.approx(row.cpu_hours) and shown["workers"] == row.workers
    assert shown["cpu_model"] == row.cpu_model and shown["machine"].startswith(row.cpu_model)
    assert client.get("/api/studies/quiet").json()["estimate"] is None


@pytest.mark.slow  # a minute and more on busy shared CPUs: a real study run
def test_the_estimate_of_a_tiny_study_is_near_what_running_it_costs(tmp_path):
    # A tiny study (seconds of training) costs about what it is estimated to, within x3 (generous: in a tiny
    # study the processes' start is much of the cost; the estimate counts each worker's, measured, but not the
    # command's own nor its live display). Compared in CPU seconds (the workers' and the command's, from the
    # kernel), not wall time: the CPUs this suite runs on are shared, and a busy machine stretches wall time,
    # not work (the pilot times CPU time for the same reason).
    url = f"sqlite:///{tmp_path / 'r.db'}"
    new_study(url, tiny_spec(runs=1, steps=300), "tiny")
    code, out, err = cli("study", "estimate", "tiny", "--json", "--workers", "1", "--pilot-seconds", "1",
                         "--db", url)
    assert code == 0, err
    predicted = json.loads(out)["cpu_hours"] * 3600
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    run = subprocess.run([sys.executable, "-m", "wqe.cli", "study", "run", "tiny", "--workers", "1", "--db", url],
                         capture_output=True, text=True, env=SUBPROCESS_ENV, cwd=tmp_path, timeout=600)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert run.returncode == 0, run.stderr
    measured = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    print(f"predicted {predicted:.1f} CPU s, measured {measured:.1f} CPU s")
    assert measured / 3 < predicted < measured * 3, (predicted, measured)


@pytest.mark.slow  # half a minute: a server and a browser (the JSON it draws is checked above)
@needs_chromium
def test_the_study_page_shows_the_recorded_estimate_beside_the_eta(tmp_path):
    from playwright.sync_api import sync_playwright

    from test_web import CHROMIUM, serve
    from wqe.store.engine import make_engine, sessions
    from wqe.study.estimate.record import record_estimate

    url = f"sqlite:///{tmp_path / 'w.db'}"
    study_id = new_study(url, tiny_spec(runs=1, steps=200), "tiny")
    est = M.Estimate(cpu_hours=12.5, wall_seconds=7200.0, peak_memory_mb=310.0, checkpoint_mb=42.0, workers=16,
                     pack=8, runs=4, packs=1, shapes=1, piloted=1, pilot_seconds=3.0, longest_pack_s=60.0,
                     machine=M.Machine("Some CPU", "AVX2", "cpu"))
    with sessions(make_engine(url))() as s:
        record_estimate(s, study_id, est)
    with serve(url) as base, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{base}/studies/tiny")
        page.wait_for_selector("#estimate:not([hidden])")
        shown = page.locator("#estimate").inner_text()
        progress = page.locator("#progress").inner_text()
        browser.close()
    assert errors == []
    assert shown.startswith("estimated on Some CPU (AVX2), cpu: 12.500 CPU-hours, 2.0 h on 16 workers"), shown
    assert "ETA" in progress
