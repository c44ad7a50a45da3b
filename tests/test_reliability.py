"""Scale-out and fault tolerance with real processes, real PostgreSQL (127.0.0.1:5432) and SQLite.

The long scenarios are marked ``slow`` (``.ci/run`` runs them after the default suite). Each records its figures
(runs, kills survived, points lost) in ``test-output/reliability.txt`` and prints them.
Without a PostgreSQL server the PostgreSQL tests skip with the reason; under ``CI=true`` they fail instead.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select

from wqe.rl import checkpoint as ck
from wqe.store.engine import make_engine, sessions
from wqe.store.models import EpisodeReturn, Run, TestPoint
from wqe.study import queue

import helpers
from helpers import SUBPROCESS_ENV, tiny_spec

ENV = SUBPROCESS_ENV
OUT = Path(os.environ.get("WQE_TEST_OUTPUT", "test-output"))


def record(capsys, line):
    OUT.mkdir(exist_ok=True)
    with open(OUT / "reliability.txt", "a") as fh:
        fh.write(line + "\n")
    with capsys.disabled():
        print(f"\n[reliability] {line}")


def new_study(url, runs, steps):
    return helpers.new_study(url, tiny_spec(runs, steps))


def start_worker(url, lease=None, extra=()):
    env = dict(ENV)
    if lease:
        env["WQE_LEASE_SECONDS"] = str(lease)
    return subprocess.Popen([sys.executable, "-m", "wqe.cli", "worker", "--db", url, *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def check_exactly_once(url, episodes, tests):
    """Every run done, with episodes 1..episodes and test points 0..tests-1, each exactly once."""
    with sessions(make_engine(url))() as s:
        runs = s.scalars(select(Run)).all()
        assert all(r.status == "done" for r in runs), {r.id: (r.status, r.error) for r in runs if r.status != "done"}
        lost = dup = 0
        for r in runs:
            eps = s.scalars(select(EpisodeReturn.episode).where(EpisodeReturn.run_id == r.id)).all()
            idx = s.scalars(select(TestPoint.idx).where(TestPoint.run_id == r.id)).all()
            lost += len(set(range(1, episodes + 1)) - set(eps)) + len(set(range(tests)) - set(idx))
            dup += len(eps) - len(set(eps)) + len(idx) - len(set(idx))
            assert sorted(eps) == list(range(1, episodes + 1)) and sorted(idx) == list(range(tests)), r.id
        return runs, lost, dup


# ------------------------------------------------------------------------------------------ default suite
def test_postgres_claims_skip_locked_rows(pg_url):
    sid = new_study(pg_url, runs=2, steps=100)
    S = sessions(make_engine(pg_url))
    with S() as a, S() as b:
        # a holds its row lock (transaction open) while b claims: b must get a different run, not wait.
        a.connection()
        q = select(Run.id).where(Run.status == "pending").order_by(Run.id).limit(1).with_for_update(skip_locked=True)
        held = a.scalar(q)
        c = queue.claim(b, "b:1", [sid])
        b.commit()  # the caller owns the transaction
        assert c is not None and c.run_id != held
        a.rollback()
    with S() as s:
        assert s.scalar(select(func.count()).select_from(Run).where(Run.status == "running")) == 1


def test_expired_lease_is_requeued_then_failed_after_max_attempts(sqlite_url):
    from datetime import timedelta

    new_study(sqlite_url, runs=1, steps=100)
    S = sessions(make_engine(sqlite_url))
    with S() as s:
        for attempt in range(1, queue.MAX_ATTEMPTS + 1):
            c = queue.claim(s, "otherhost:1")
            assert c is not None and c.attempt == attempt
            assert queue.resume_at(s, c, "otherhost:1")  # as a worker starts: no checkpoint, a clean start
            s.execute(EpisodeReturn.__table__.insert().values(run_id=c.run_id, episode=1, step=100, ret=-1.0))
            s.commit()
            # the worker on another host went silent: after the lease the reaper acts
            assert queue.reap(s, now=queue.utcnow() + timedelta(seconds=queue.LEASE_SECONDS + 1)) == 1
            s.commit()  # the caller owns the transaction: the next claim begins its own
        run = s.get(Run, c.run_id)
        s.refresh(run)
        assert run.status == "failed" and "gave up after 3 attempts: its lease expired" in run.error
        # a restarted attempt without a checkpoint starts clean: the new owner drops the last attempt's point
        run.status, run.attempts = "pending", 0
        s.commit()
        c = queue.claim(s, "me:1")
        assert not queue.resume_at(s, c, "not-me:2")  # only the run's owner may
        assert s.scalar(select(func.count()).select_from(EpisodeReturn).where(EpisodeReturn.run_id == c.run_id)) == 1
        assert queue.resume_at(s, c, "me:1")
        assert s.scalar(select(func.count()).select_from(EpisodeReturn).where(EpisodeReturn.run_id == c.run_id)) == 0


def test_reap_hands_back_the_runs_of_workers_known_dead_at_once(sqlite_url):
    # An executor that saw a worker die on another host (a Ray actor) need not wait for the lease.
    new_study(sqlite_url, runs=1, steps=100)
    S = sessions(make_engine(sqlite_url))
    with S() as s:
        a = queue.claim(s, "farhost:11")
        s.commit()  # the caller owns the transaction: each claim begins its own
        b = queue.claim(s, "farhost:12")
        s.commit()
        assert queue.reap(s) == 0  # leases valid, pids of another host: nothing to do yet
        assert queue.reap(s, dead={"farhost:11"}) == 1
        assert s.get(Run, a.run_id).status == "pending" and s.get(Run, b.run_id).status == "running"


def test_reap_sees_a_dead_worker_only_in_its_own_host_boot_and_pid_namespace(sqlite_url):
    # Containers can share a hostname but not a PID namespace: a pid that is dead here may be alive in the other.
    import socket
    from datetime import timedelta

    from wqe.study.lease import host_tag, local_owner

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host, (boot, ns) = socket.gethostname(), host_tag().split(".")
    others = [f"{host}:{dead.pid}",  # the old host:pid form: which namespace it ran in is unknown
              f"{host}:{boot}.{int(ns) + 1 if ns.isdigit() else 1}:{dead.pid}",  # another container of this host
              f"{host}:{'0' * 8 if boot != '0' * 8 else '1' * 8}.{ns}:{dead.pid}",  # another machine of this name
              f"{host}:{boot}.{ns}:{os.getpid()}"]  # alive here
    new_study(sqlite_url, runs=2, steps=100)  # 8 runs
    S = sessions(make_engine(sqlite_url))
    with S() as s:
        held = {}
        for w in [*others, local_owner(dead.pid)]:
            held[w] = queue.claim(s, w).run_id
            s.commit()  # each claim begins its own transaction
        assert others[-1] == local_owner(os.getpid())
        assert queue.reap(s) == 1  # only this namespace's dead pid, at once
        s.commit()
        assert s.get(Run, held[local_owner(dead.pid)]).status == "pending"
        assert all(s.get(Run, held[w]).status == "running" for w in others)  # they wait for their lease
        later = queue.utcnow() + timedelta(seconds=queue.LEASE_SECONDS + 1)
        assert queue.reap(s, now=later) == len(others)


def test_zombie_worker_cannot_write_after_losing_its_lease(sqlite_url):
    from wqe.study.worker import LeaseLost, StoreWriter
    from wqe.rl.trainer import EpisodeRecord

    new_study(sqlite_url, runs=1, steps=100)
    S = sessions(make_engine(sqlite_url))
    with S() as s:
        old = queue.claim(s, "zombie:1")
        s.execute(Run.__table__.update().values(status="pending"))  # as if reaped
        s.commit()
        new = queue.claim(s, "fresh:2")
        s.commit()
    w = StoreWriter(S, old, "zombie:1")
    w.on_episode(EpisodeRecord(1, 100, -5.0))
    with pytest.raises(LeaseLost):
        w.flush()
    with S() as s:
        assert s.scalar(select(func.count()).select_from(EpisodeReturn)) == 0 and new.attempt == 2


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=["SIGINT", "SIGTERM", "SIGHUP"])
@pytest.mark.parametrize("moment", ["claim committed", "pack finishing"])
def test_ctrl_c_at_any_moment_gives_the_claimed_runs_back(sqlite_url, monkeypatch, request, moment, sig):
    # The race behind a flaky SIGINT pool test: a Ctrl-C that lands right after a claim commits (before
    # the worker holds the claims) left the runs "running" until their lease expired. Deliver SIGINT to this
    # process at exactly that moment, and at the moment a pack's first run is recorded done.
    from wqe.study import worker

    new_study(sqlite_url, runs=1, steps=100)  # 4 one-episode runs of one ensemble
    target = (queue, "claim_pack") if moment == "claim committed" else (queue, "finish")
    original = getattr(*target)
    fired = []

    def then_interrupt(*args, **kwargs):
        out = original(*args, **kwargs)
        if not fired:
            fired.append(True)
            os.kill(os.getpid(), sig)  # Python raises it at the next bytecode
        return out

    monkeypatch.setattr(*target, then_interrupt)
    # Python's own Ctrl-C handler, even if whatever launched the tests left SIGINT ignored (a background job).
    # SIGTERM and SIGHUP as the CLI sets them up: the same as Ctrl-C.
    from wqe.study.worker.signals import stop_signals_as_ctrl_c

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    request.addfinalizer(lambda: [signal.signal(s, h) for s, h in previous.items()])
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)  # even if whatever launched the tests ignores it (nohup)
    stop_signals_as_ctrl_c()
    with pytest.raises(KeyboardInterrupt):
        worker.work(sqlite_url, pack=2)
    with sessions(make_engine(sqlite_url))() as s:
        states = dict(s.execute(select(Run.status, func.count()).group_by(Run.status)).all())
        pending = s.scalars(select(Run).where(Run.status == "pending")).all()
    assert states.get("running", 0) == 0, states
    assert states == ({"pending": 4} if moment == "claim committed" else {"done": 1, "pending": 3}), states
    assert all(r.attempts == 0 and r.worker is None for r in pending)  # a given-back attempt is not counted


def test_bad_database_url_and_unreachable_server_are_one_line(tmp_path):
    for url, msg in (("postgresql+psycopg://nobody@127.0.0.1:1/x", "cannot open database"),
                     ("mysql+nosuchdriver://x/y", "bad database URL")):
        out = subprocess.run([sys.executable, "-m", "wqe.cli", "worker", "--db", url], env=ENV, capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 2 and msg in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


# ------------------------------------------------------------------------------------------------- slow
@pytest.mark.slow
@pytest.mark.parametrize("backend,workers", [("postgresql", 4), ("sqlite", 2)])
def test_workers_drain_a_queue_exactly_once(backend, workers, request, capsys):
    url = request.getfixturevalue("pg_url" if backend == "postgresql" else "sqlite_url")
    new_study(url, runs=75, steps=100)  # 300 one-episode runs
    t0 = time.time()
    procs = [start_worker(url) for _ in range(workers)]
    for p in procs:
        out, err = p.communicate(timeout=900)
        assert p.returncode == 0, err
        assert "locked" not in err
    runs, lost, dup = check_exactly_once(url, episodes=1, tests=2)
    assert len(runs) == 300 and all(r.attempts == 1 for r in runs)
    used = {r.worker for r in runs}
    assert len(used) == workers  # every worker took part
    record(capsys, f"drain {backend}: {len(runs)} runs by {workers} workers in {time.time() - t0:.0f} s, "
                   f"each trained exactly once; lost 0, duplicated {dup}, points lost {lost}")


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["postgresql", "sqlite"])
def test_kill_9_worker_mid_run_is_requeued_and_finishes(backend, request, capsys):
    url = request.getfixturevalue("pg_url" if backend == "postgresql" else "sqlite_url")
    new_study(url, runs=1, steps=1200)  # 4 runs of 12 episodes
    # A short lease so the killed worker's run comes back soon (10 s, the shortest allowed) leaves a loaded
    # machine's heartbeats (every 2.5 s) slack, so a live worker never loses its run to the reaper.
    procs = [start_worker(url, lease=10) for _ in range(2)]
    S = sessions(make_engine(url))
    victim = None
    t0 = time.time()
    while victim is None and time.time() - t0 < 300:
        with S() as s:
            for r in s.scalars(select(Run).where(Run.status == "running")):
                n = s.scalar(select(func.count()).select_from(EpisodeReturn).where(EpisodeReturn.run_id == r.id))
                if n >= 2:
                    victim = r
                    break
        time.sleep(0.2)
    assert victim is not None
    pid = int(victim.worker.rsplit(":", 1)[1])
    os.kill(pid, signal.SIGKILL)
    survivors = [p for p in procs if p.pid != pid]
    survivors.append(start_worker(url, lease=10))  # as a new worker joining later would
    for p in survivors:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    runs, lost, dup = check_exactly_once(url, episodes=12, tests=13)
    with S() as s:
        again = s.get(Run, victim.id)
        assert again.attempts == 2 and again.worker != victim.worker
    record(capsys, f"kill -9 {backend}: 1 worker killed mid-run (run {victim.id}), {len(runs)} runs done, "
                   f"kills survived 1, points lost {lost}, duplicated {dup}")


@pytest.mark.slow
def test_two_writers_and_the_dashboard_share_sqlite_for_a_minute(sqlite_url, capsys):
    import urllib.request

    new_study(sqlite_url, runs=20, steps=600)  # more work than a minute
    workers = [start_worker(sqlite_url) for _ in range(2)]
    port = 18000 + os.getpid() % 1000
    server = subprocess.Popen([sys.executable, "-m", "wqe.cli", "serve", "--db", sqlite_url, "--port", str(port)],
                              env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    base = f"http://127.0.0.1:{port}/api/studies"
    try:
        # First wait for the server to answer: its start (importing scipy, fastapi...) takes over 10 s on a
        # busy 2-core machine. From then on every request counts.
        up = time.time() + 180
        while server.poll() is None and time.time() < up:
            try:
                with urllib.request.urlopen(base, timeout=10):
                    break
            except OSError:
                time.sleep(0.2)
        assert server.poll() is None and time.time() < up, "the dashboard never answered"
        t0, ok, bad = time.time(), 0, []
        while time.time() - t0 < 60:
            for path in ("", "/s", "/s/tables", "/s/curves", "/s/runs"):
                try:
                    with urllib.request.urlopen(base + path, timeout=10) as resp:
                        ok += resp.status == 200
                except Exception as err:  # noqa: BLE001 - a real failure: the server is up
                    bad.append(f"{path}: {err}")
            time.sleep(0.1)
        # The writers must have finished runs meanwhile; on a slow or busy machine give them the time they need.
        deadline = time.time() + 600
        while time.time() < deadline:
            with sessions(make_engine(sqlite_url))() as s:
                if s.scalar(select(func.count()).select_from(Run).where(Run.status == "done")) >= 2:
                    break
            time.sleep(0.5)
    finally:
        for w in workers:
            w.send_signal(signal.SIGINT)
        errs = [w.communicate(timeout=120)[1] for w in workers]
        server.terminate()
        server_out = server.communicate(timeout=30)[0]
    assert not bad, bad[:5]
    assert all("locked" not in e for e in errs) and "locked" not in server_out
    with sessions(make_engine(sqlite_url))() as s:
        done = s.scalar(select(func.count()).select_from(Run).where(Run.status == "done"))
        failed = s.scalar(select(func.count()).select_from(Run).where(Run.status == "failed"))
    assert failed == 0 and done >= 2
    record(capsys, f"sqlite sharing: 2 writers + dashboard for 60 s, {ok} dashboard requests answered, "
                   f"{done} runs done meanwhile, 0 'database is locked'")


@pytest.mark.slow
def test_postgres_restart_mid_study(pg_url, capsys):
    new_study(pg_url, runs=2, steps=600)  # 8 runs
    procs = [start_worker(pg_url, lease=30) for _ in range(2)]
    engine = make_engine(pg_url)
    S = sessions(engine)
    t0 = time.time()
    while time.time() - t0 < 300:
        with S() as s:
            if s.scalar(select(func.count()).select_from(EpisodeReturn)) >= 3:
                break
        time.sleep(0.2)
    engine.dispose()
    version = subprocess.run(["ls", "/etc/postgresql"], capture_output=True, text=True).stdout.split()[0]
    restart = subprocess.run(["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", "restart"],
                             capture_output=True, text=True, timeout=120)
    assert restart.returncode == 0, restart.stderr
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    runs, lost, dup = check_exactly_once(pg_url, episodes=6, tests=7)
    record(capsys, f"postgres restart: server restarted mid-study, {len(runs)} runs done, points lost {lost}, "
                   f"duplicated {dup}")


@pytest.mark.slow
def test_sqlite_locked_by_another_writer(sqlite_url, capsys):
    import sqlite3

    new_study(sqlite_url, runs=2, steps=400)
    # One run a claim: with the default pack of 8 the first worker to start takes all 8 runs and the other
    # rightly ends at once (nothing left to claim), which is not what this scenario is about.
    procs = [start_worker(sqlite_url, extra=("--pack", "1")) for _ in range(2)]
    S = sessions(make_engine(sqlite_url))
    deadline = time.time() + 600
    while True:
        with S() as s:
            if s.scalar(select(func.count()).select_from(EpisodeReturn)) >= 2:
                unfinished = s.scalar(select(func.count()).select_from(Run).where(Run.status != "done"))
                break
        failed = [p for p in procs if p.poll() not in (None, 0)]
        assert not failed, f"a worker failed before the lock: {failed[0].communicate()[1][-2000:]}"
        assert time.time() < deadline, "the workers never started"
        time.sleep(0.2)
    assert unfinished > 0, "every run ended before the lock was taken: the scenario tested nothing"
    con = sqlite3.connect(sqlite_url.replace("sqlite:///", ""), isolation_level=None)
    con.execute("BEGIN EXCLUSIVE")  # another writer holds the database for 8 seconds
    time.sleep(8)
    con.execute("COMMIT")
    con.close()
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    runs, lost, dup = check_exactly_once(sqlite_url, episodes=4, tests=5)
    record(capsys, f"sqlite exclusive lock: held 8 s by another writer, {len(runs)} runs done, points lost {lost}")


# ------------------------------------------------------------------ stop signals (SIGTERM = Ctrl-C), real processes
STOP_STEPS = 1000  # 4 runs of 10 episodes: long enough to be stopped mid-run


def descendants(pid):
    """Every live process below ``pid``, read from /proc (psutil may not be installed)."""
    children = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue  # it ended meanwhile
            if fields[0] != "Z":
                children.setdefault(int(fields[1]), []).append(int(entry))
    found, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            found.append(c)
            todo.append(c)
    return found


def process_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def worker_pids(pid):
    """The spawned worker processes below ``pid`` (not multiprocessing's resource tracker)."""
    out = []
    for p in descendants(pid):
        try:
            with open(f"/proc/{p}/cmdline", "rb") as fh:
                if b"spawn_main" in fh.read():
                    out.append(p)
        except OSError:
            pass
    return out


def wait_until(pred, what, timeout=300):
    deadline = time.time() + timeout
    while not pred():
        assert time.time() < deadline, f"timed out waiting until {what}"
        time.sleep(0.2)


def results(url):
    """Each run's stored curves and performance, keyed by its cell and seed (ids differ between databases)."""
    with sessions(make_engine(url))() as s:
        out = {}
        for r in s.scalars(select(Run)):
            eps = s.execute(select(EpisodeReturn.episode, EpisodeReturn.step, EpisodeReturn.ret)
                            .where(EpisodeReturn.run_id == r.id).order_by(EpisodeReturn.episode)).all()
            tps = s.execute(select(TestPoint.idx, TestPoint.step, TestPoint.ret)
                            .where(TestPoint.run_id == r.id).order_by(TestPoint.idx)).all()
            out[(r.env, r.group_name, r.aggregation, r.mode, r.seed)] = (r.status, r.performance, [tuple(e) for e in eps],
                                                                        [tuple(t) for t in tps])
        return out


def stop_command(kind, url):
    ckpt = ("--checkpoint-every", "1")
    if kind == "study run":
        return ["study", "run", "s", "--workers", "2", "--db", url, *ckpt]
    if kind == "worker --processes 2":
        return ["worker", "--processes", "2", "--pack", "2", "--db", url, *ckpt]
    return ["worker", "--pack", "2", "--db", url, *ckpt]


def start_cli(args, cwd, env=None):
    """The CLI in a session of its own (a signal reaches only whom the test sends it to), SIGINT not ignored."""
    err = open(cwd / "stderr.txt", "w")
    return subprocess.Popen([sys.executable, "-m", "wqe.cli", *args], cwd=cwd, env=env or ENV,
                            stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The stop tests' study trained without interruption (its checkpoints as theirs): what every stopped and
    resumed copy must store, bit for bit."""
    folder = tmp_path_factory.mktemp("reference")
    url = f"sqlite:///{folder / 'wqe.db'}"
    new_study(url, runs=1, steps=STOP_STEPS)
    out = subprocess.run([sys.executable, "-m", "wqe.cli", *stop_command("study run", url)], cwd=folder, env=ENV,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr
    ref = results(url)
    assert len(ref) == 4 and all(v[0] == "done" and len(v[2]) == 10 for v in ref.values())
    return ref


def wait_training_with_a_checkpoint(url, folder):
    S = sessions(make_engine(url))

    def ready():
        with S() as s:
            running = s.scalar(select(func.count()).select_from(Run).where(Run.status == "running"))
        return running >= 1 and any(folder.rglob("run-*.ckpt"))
    wait_until(ready, "runs train and a checkpoint exists")


def running_count(url):
    with sessions(make_engine(url))() as s:
        return s.scalar(select(func.count()).select_from(Run).where(Run.status == "running"))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["study run", "worker --processes 2", "worker"])
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT], ids=["SIGTERM", "SIGHUP", "SIGINT"])
def test_a_stop_signal_to_the_parent_alone_stops_every_worker_gracefully(tmp_path, uninterrupted, kind, sig):
    # docker stop, systemd and a SLURM time limit send SIGTERM to the parent alone: it must do what Ctrl-C
    # does, for its spawned workers too: checkpoint at the end of the step, give the runs back, be gone.
    if kind != "study run" and sig == signal.SIGHUP:
        pytest.skip("SIGHUP is handled by the same code as SIGTERM; once (study run) is enough")
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    new_study(url, runs=1, steps=STOP_STEPS)
    proc = start_cli(stop_command(kind, url), tmp_path)
    folder = tmp_path / "wqe.db.checkpoints"
    wait_training_with_a_checkpoint(url, folder)
    tree = descendants(proc.pid)
    assert len(worker_pids(proc.pid)) == (0 if kind == "worker" else 2)
    os.kill(proc.pid, sig)  # the parent only
    proc.wait(timeout=300)
    wait_until(lambda: not any(process_alive(p) for p in tree), "every child process is gone", timeout=120)
    assert proc.returncode == 130, (tmp_path / "stderr.txt").read_text()
    assert running_count(url) == 0  # given back at once, not left for the lease to run out
    files = list(folder.rglob("run-*.ckpt"))
    assert files and all(ck.header(f)["step"] > 0 for f in files)
    again = subprocess.run([sys.executable, "-m", "wqe.cli", "--log-level", "info", *stop_command("study run", url)],
                           cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr
    assert again.stderr.count("resumes from its checkpoint") >= 1, again.stderr
    assert results(url) == uninterrupted  # resumed bit-exactly: every point once, every number the same
    check_exactly_once(url, episodes=10, tests=11)


@pytest.mark.slow
def test_a_second_sigterm_stops_at_once(tmp_path, uninterrupted):
    # Workers that cannot stop gracefully (here: frozen by SIGSTOP) hold the first SIGTERM's graceful stop up
    # for the grace period (600 s here); a second SIGTERM stops them at once.
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    new_study(url, runs=1, steps=STOP_STEPS)
    proc = start_cli(stop_command("study run", url), tmp_path, env={**ENV, "WQE_STOP_GRACE_SECONDS": "600"})
    folder = tmp_path / "wqe.db.checkpoints"
    wait_training_with_a_checkpoint(url, folder)
    tree, workers = descendants(proc.pid), worker_pids(proc.pid)
    assert len(workers) == 2
    for p in workers:
        os.kill(p, signal.SIGSTOP)
    os.kill(proc.pid, signal.SIGTERM)
    log = tmp_path / "stderr.txt"
    wait_until(lambda: "a second stop signal: stop at once" in log.read_text(), "the graceful stop began")
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGTERM)
    proc.wait(timeout=300)
    wait_until(lambda: not any(process_alive(p) for p in tree), "every child process is gone", timeout=120)
    assert time.monotonic() - t0 < 300, "the second SIGTERM waited for the graceful stop's 600 s"
    assert proc.returncode == 130, log.read_text()
    assert running_count(url) == 0
    again = subprocess.run([sys.executable, "-m", "wqe.cli", *stop_command("study run", url)], cwd=tmp_path, env=ENV,
                           capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr
    assert results(url) == uninterrupted  # from their last periodic checkpoints, still bit-exact
