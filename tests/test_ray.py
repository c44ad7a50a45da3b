"""Ray executor (the optional ``ray`` extra): actors drain a study through the same queue as every worker.

Each test runs a local Ray cluster (``ray.init(num_cpus=2)``). Without Ray installed they skip with the reason;
``.ci/run`` installs the extra, so there they run.
"""

import subprocess
import sys
import threading
import time

import pytest
from sqlalchemy import func, select

from wqe.store.engine import make_engine, sessions
from wqe.store.models import EpisodeReturn, Run
from wqe.study.lease import local_owner
from wqe.study.worker import CheckpointSettings

import helpers
from helpers import SUBPROCESS_ENV, tiny_spec
from test_reliability import check_exactly_once, record, uninterrupted  # noqa: F401 - a fixture

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")

from wqe.study.ray_executor import LOCAL_SYSTEM_CONFIG, RayExecutor  # noqa: E402

OFF = CheckpointSettings(None, 0.0)


@pytest.fixture(scope="module")
def local_ray():
    # address="local": a cluster of its own, never one that another process on this machine started; its
    # workers at niceness 0, as RayExecutor's own local cluster, so that a busy machine does not starve them
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             _system_config=LOCAL_SYSTEM_CONFIG)
    yield
    ray.shutdown()


#: Starts a RayExecutor in a process of its own, with no address, and prints its cluster's CPUs, its actor's
#: niceness and the driver's.
NICENESS_PROBE = """
import os, sys
from wqe.study.ray_executor import RayExecutor
from wqe.study.worker import CheckpointSettings
ex = RayExecutor(sys.argv[1], None, workers=1, checkpoints=CheckpointSettings(None, 0.0), init_kwargs={"num_cpus": 1})
try:
    wid, _ = ex.ray.get(ex.actor_class.remote().where.remote(), timeout=240)
    pid = int(wid.rsplit(":", 1)[1])
    print(ex.ray.cluster_resources()["CPU"], os.getpriority(os.PRIO_PROCESS, pid), os.getpriority(os.PRIO_PROCESS, os.getpid()))
finally:
    ex.close()
"""


def test_a_local_cluster_s_actors_run_at_the_driver_s_niceness(local_ray, sqlite_url):
    # Ray's workers run at niceness 15 by default: beside two busy nice-0 processes such an actor got about 4% of
    # a core here. The local cluster RayExecutor starts must give its actors the driver's priority, as the
    # local pool's processes have; and it must be its own cluster (1 CPU), not this module's (2 CPUs).
    helpers.new_study(sqlite_url, tiny_spec(runs=1, steps=200))
    env = {k: v for k, v in SUBPROCESS_ENV.items() if k != "RAY_ADDRESS"}
    out = subprocess.run([sys.executable, "-c", NICENESS_PROBE, sqlite_url], env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    cpus, actor, driver = out.stdout.split()[-3:]
    assert float(cpus) == 1.0
    assert int(actor) == int(driver)


def test_actors_drain_a_study_exactly_once(local_ray, sqlite_url, capsys):
    helpers.new_study(sqlite_url, tiny_spec(runs=3, steps=200))  # 12 runs of 2 episodes
    ex = RayExecutor(sqlite_url, None, workers=2, pack=2, checkpoints=OFF)
    assert ex.workers == 2 and not ex.owns_ray
    t0 = time.time()
    try:
        ended = ex.run()
    finally:
        ex.close()
    runs, lost, dup = check_exactly_once(sqlite_url, episodes=2, tests=3)
    assert ended == 12 and len(runs) == 12 and all(r.attempts == 1 for r in runs)
    record(capsys, f"ray drain: {len(runs)} runs by 2 Ray actors in {time.time() - t0:.0f} s, each trained exactly "
                   f"once; points lost {lost}, duplicated {dup}")


@pytest.mark.parametrize("how", ["ray.kill", "process crash"])
def test_a_killed_actor_s_runs_are_requeued_and_the_study_finishes(local_ray, sqlite_url, capsys, how):
    # ray.kill, or a crash of the actor's process (SIGKILL): the driver hands its runs back at once and a new
    # actor takes its place.
    import os
    import signal

    helpers.new_study(sqlite_url, tiny_spec(runs=1, steps=800))  # 4 runs of 8 episodes
    ex = RayExecutor(sqlite_url, None, workers=2, pack=1, checkpoints=OFF)
    S = sessions(make_engine(sqlite_url))
    killed = []

    def kill_one():
        # Once a run is in flight with points stored, kill the actor that holds it, for good.
        if killed:
            return
        with S() as s:
            for r in s.scalars(select(Run).where(Run.status == "running")):
                n = s.scalar(select(func.count()).select_from(EpisodeReturn).where(EpisodeReturn.run_id == r.id))
                if n >= 2:
                    for call, (actor, where) in ex._calls.items():
                        wid = ray.get(where)[0]
                        if wid == r.worker:
                            if how == "ray.kill":
                                ray.kill(actor, no_restart=True)
                            else:
                                os.kill(int(wid.rsplit(":", 1)[1]), signal.SIGKILL)
                            killed.append((r.id, wid, actor))
                            return

    try:
        ex.run(on_tick=kill_one, tick_s=0.2)
    finally:
        ex.close()
    assert killed, "no run was in flight long enough to kill its actor"
    run_id, wid, actor = killed[0]
    assert actor not in ex.actors  # buried, its runs handed back
    runs, lost, dup = check_exactly_once(sqlite_url, episodes=8, tests=9)
    victim = next(r for r in runs if r.id == run_id)
    assert victim.attempts == 2 and victim.worker != wid  # requeued at once, finished by another worker process
    assert all(r.attempts == 1 for r in runs if r.id != run_id)
    record(capsys, f"ray {how}: actor {wid} killed mid-run (run {run_id}), a new actor replaced it, {len(runs)} "
                   f"runs done, points lost {lost}, duplicated {dup}")


def test_ray_and_plain_workers_share_one_queue(local_ray, sqlite_url, capsys):
    helpers.new_study(sqlite_url, tiny_spec(runs=5, steps=200))  # 20 runs
    plain = subprocess.Popen([sys.executable, "-m", "wqe.cli", "worker", "--db", sqlite_url, "--pack", "2"],
                             env=SUBPROCESS_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ex = RayExecutor(sqlite_url, None, workers=1, pack=2, checkpoints=OFF)
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("ended", ex.run()))
    t.start()
    try:
        _, err = plain.communicate(timeout=600)
        t.join(timeout=600)
    finally:
        if plain.poll() is None:
            plain.kill()
        ex.close()
    assert plain.returncode == 0, err
    runs, lost, dup = check_exactly_once(sqlite_url, episodes=2, tests=3)
    assert len(runs) == 20 and all(r.attempts == 1 for r in runs)
    by_plain = sum(r.worker == local_owner(plain.pid) for r in runs)
    assert result["ended"] + by_plain == 20  # every run ended by one of the two, none by both
    record(capsys, f"ray + plain worker: {len(runs)} runs shared by a Ray actor ({result['ended']}) and a platform "
                   f"worker ({by_plain}), each trained exactly once, duplicated {dup}")


def test_stop_gives_the_runs_back_checkpointed(local_ray, sqlite_url, tmp_path):
    from wqe.rl import checkpoint as ck

    helpers.new_study(sqlite_url, tiny_spec(runs=1, steps=3000))  # 4 long runs
    folder = tmp_path / "ckpt"
    ex = RayExecutor(sqlite_url, None, workers=1, pack=4, checkpoints=CheckpointSettings(str(folder), 600.0))
    S = sessions(make_engine(sqlite_url))

    def stop_when_running():
        with S() as s:
            if s.scalar(select(func.count()).select_from(EpisodeReturn)) >= 4:
                raise KeyboardInterrupt  # as a Ctrl-C in the driver

    try:
        with pytest.raises(KeyboardInterrupt):
            ex.run(on_tick=stop_when_running, tick_s=0.2)
    finally:
        ex.close()
    with S() as s:
        states = dict(s.execute(select(Run.status, func.count()).group_by(Run.status)).all())
    assert states == {"pending": 4}  # given back, not left running for the reaper
    files = list(folder.rglob("run-*.ckpt"))
    assert len(files) == 4 and all(ck.header(f)["step"] > 0 for f in files)  # saved where they stopped


@pytest.mark.slow
def test_sigterm_to_the_ray_driver_stops_its_actors_gracefully(tmp_path, uninterrupted):  # noqa: F811
    # ray.init makes SIGTERM end the driver at once (sys.exit), which left the actors' runs running: a SIGTERM
    # (docker stop, systemd, SLURM) must be the graceful stop of Ctrl-C, its cluster and every actor gone after.
    import os
    import signal

    from test_reliability import (STOP_STEPS, descendants, process_alive, results, running_count, start_cli,
                                  stop_command, wait_training_with_a_checkpoint, wait_until)
    from wqe.rl import checkpoint as ck

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    helpers.new_study(url, tiny_spec(runs=1, steps=STOP_STEPS))
    proc = start_cli([*stop_command("study run", url), "--executor", "ray"], tmp_path)
    folder = tmp_path / "wqe.db.checkpoints"
    wait_training_with_a_checkpoint(url, folder)
    tree = descendants(proc.pid)
    os.kill(proc.pid, signal.SIGTERM)  # the driver only
    proc.wait(timeout=300)
    wait_until(lambda: not any(process_alive(p) for p in tree), "every Ray process is gone", timeout=120)
    assert proc.returncode == 130, (tmp_path / "stderr.txt").read_text()
    assert running_count(url) == 0
    files = list(folder.rglob("run-*.ckpt"))
    assert files and all(ck.header(f)["step"] > 0 for f in files)
    again = subprocess.run([sys.executable, "-m", "wqe.cli", *stop_command("study run", url)], cwd=tmp_path,
                           env=SUBPROCESS_ENV, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr
    assert results(url) == uninterrupted  # resumed bit-exactly


@pytest.mark.slow
def test_a_lost_node_s_runs_resume_from_their_checkpoints(pg_url, tmp_path, monkeypatch, uninterrupted, capsys):  # noqa: F811
    # A node lost mid-run (its raylet and actors gone, as when a spot instance is reclaimed), on Ray's own
    # multi-node test cluster (separate raylets on this host): the study finishes, the lost runs are trained again
    # from their checkpoints, nothing is stored twice, and every number is an uninterrupted study's.
    from ray.cluster_utils import Cluster
    from test_reliability import STOP_STEPS, results
    from wqe.rl import checkpoint as ck

    if ray.is_initialized():
        ray.shutdown()  # this test needs a cluster of its own
    monkeypatch.setenv("WQE_LEASE_SECONDS", "10")  # the actors' reapers, should a lost worker's id be unknown
    helpers.new_study(pg_url, tiny_spec(runs=1, steps=STOP_STEPS))  # the stop tests' study: 4 runs of 10 episodes
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "_system_config": LOCAL_SYSTEM_CONFIG})
    node = cluster.add_node(num_cpus=1)
    folder = tmp_path / "ckpt"
    try:
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        ex = RayExecutor(pg_url, None, workers=2, pack=2, checkpoints=CheckpointSettings(str(folder), 1.0))
        S = sessions(make_engine(pg_url))
        lost = {}

        def lose_the_node():
            # Once a run held by an actor of the added node has a checkpoint past step 0, remove the node.
            if lost:
                return
            on_node = {}
            for actor, where in list(ex._calls.values()):
                try:
                    wid, node_id = ray.get(where, timeout=1)
                except Exception:  # noqa: BLE001 - not placed yet
                    continue
                if node_id == node.node_id:
                    on_node[wid] = actor
            with S() as s:
                held = s.execute(select(Run.id, Run.worker).where(Run.status == "running")).all()
            victims = [(r, w) for r, w in held if w in on_node]
            files = {int(f.stem.split("-")[1]): f for f in folder.rglob("run-*.ckpt")}
            if victims and all(r in files and ck.header(files[r])["step"] > 0 for r, _ in victims):
                lost.update({r: w for r, w in victims})
                cluster.remove_node(node)

        ex.run(on_tick=lose_the_node, tick_s=0.5)
        ex.close()
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert lost, "no run of the added node was in flight with a checkpoint"
    runs, n_lost, dup = check_exactly_once(pg_url, episodes=10, tests=11)
    assert {r.id for r in runs if r.attempts == 2} == set(lost)  # the lost runs trained again, once each
    assert all(r.attempts == 1 for r in runs if r.id not in lost) and all(r.worker not in lost.values() for r in runs)
    assert results(pg_url) == uninterrupted  # resumed from their checkpoints: every number as if never lost
    assert not list(folder.rglob("run-*.ckpt"))  # every run done: no checkpoint left
    record(capsys, f"ray node lost: runs {sorted(lost)} lost with their node, resumed elsewhere; {len(runs)} runs done,"
                   f" points lost {n_lost}, duplicated {dup}")
