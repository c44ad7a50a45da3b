"""The study layer's plumbing on its own: the transaction idiom, the lease, the pack-size and worker-count rules."""

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from helpers import new_study as _new_study, tiny_spec
from wqe.store.engine import make_engine, sessions
from wqe.store.models import Run
from wqe.study import queue, txn
from wqe.study.lease import RUN_LEASE
from wqe.study.remaining import pack_size
from wqe.vocab import RunStatus


def new_study(url, runs, steps):
    return _new_study(url, tiny_spec(runs, steps))


def test_a_transaction_commits_on_success_and_rolls_back_on_error(sqlite_url):
    new_study(sqlite_url, runs=1, steps=100)
    S = sessions(make_engine(sqlite_url))

    def take_all(s, worker):
        return queue.claim_pack(s, worker, None, 2)

    def take_then_fail(s):
        queue.claim(s, "doomed:1")
        raise ValueError("boom")

    with pytest.raises(ValueError):
        txn.transaction(S, take_then_fail, what="a failing claim")
    with S() as s:  # rolled back: nothing is running (and the claim was made, then undone)
        assert s.scalar(select(func.count()).select_from(Run).where(Run.status == RunStatus.running)) == 0
    claims = txn.transaction(S, take_all, "me:1", what="claiming")
    with S() as s:  # committed: both claims are visible to another session
        running = s.scalars(select(Run.id).where(Run.status == RunStatus.running, Run.worker == "me:1")).all()
    assert sorted(running) == sorted(c.run_id for c in claims) and len(claims) == 2


def test_a_transaction_retries_what_is_retryable_in_a_fresh_session(monkeypatch):
    monkeypatch.setattr(txn.time, "sleep", lambda s: None)
    seen, tries = [], []

    class FakeSession:
        def __enter__(self):
            seen.append(self)
            return self

        def __exit__(self, *exc):
            return False

        def commit(self):
            tries.append("commit")

        def rollback(self):
            tries.append("rollback")

    def flaky(s):
        if len(seen) < 3:
            raise OperationalError("SELECT 1", {}, Exception("database is locked"))
        return "ok"

    assert txn.transaction(FakeSession, flaky, what="flaky") == "ok"
    assert len(set(map(id, seen))) == 3 and tries == ["rollback", "rollback", "commit"]

    def down():
        raise OperationalError("SELECT 1", {}, Exception("down"))

    with pytest.raises(RuntimeError, match="database unavailable"):  # patience has a budget
        txn.with_retry(down, "never", budget_s=0.5)


def test_a_lease_is_won_by_one_holder_and_only_its_holder_renews_or_ends_it(sqlite_url):
    new_study(sqlite_url, runs=1, steps=100)
    S = sessions(make_engine(sqlite_url))
    with S() as s:
        run_id = s.scalar(select(Run.id).order_by(Run.id))
        pending = Run.status == RunStatus.pending
        assert RUN_LEASE.grant(s, run_id, "a:1", pending, status=RunStatus.running)
        assert not RUN_LEASE.grant(s, run_id, "b:2", pending, status=RunStatus.running)  # taken
        first = s.get(Run, run_id).lease_expires
        assert RUN_LEASE.renew(s, run_id, "a:1") and not RUN_LEASE.renew(s, run_id, "b:2")
        s.expire_all()
        assert s.get(Run, run_id).lease_expires >= first
        assert not RUN_LEASE.end(s, run_id, "b:2", status=RunStatus.pending)
        assert RUN_LEASE.end(s, run_id, "a:1", status=RunStatus.pending)
        s.expire_all()
        run = s.get(Run, run_id)
        assert run.worker is None and run.lease_expires is None and run.status == RunStatus.pending


@pytest.mark.parametrize("asked, expected, workers, size", [
    (8, 10, 2, 5),   # ceil(10 / 2): both workers get a pack, none idles
    (8, 100, 2, 8),  # as asked
    (8, 3, 2, 2),    # ceil(3 / 2)
    (8, 0, 2, 1),    # at least one
    (1, 50, 4, 1),
])
def test_pack_size_is_an_even_share_of_the_expected_runs(asked, expected, workers, size):
    assert pack_size(asked, expected, workers) == size


def test_worker_count_is_capped_at_the_cores_unless_oversubscribed(monkeypatch):
    from wqe.study import executors

    monkeypatch.setattr(executors, "cores", lambda: 4)
    assert executors.worker_count(0) == (4, 4)
    assert executors.worker_count(2) == (2, 4)
    assert executors.worker_count(9) == (4, 4)
    assert executors.worker_count(9, oversubscribe=True) == (9, 4)


def test_owner_ids_name_the_host_and_process_and_a_stream_holder_uniquely():
    import os
    import socket

    from wqe.study.lease import owner_id

    host, tag, pid = owner_id().split(":")  # what the reaper parses for local workers: host, boot and PID namespace
    boot, ns = tag.split(".")
    with open("/proc/sys/kernel/random/boot_id") as fh:
        assert boot == fh.read().strip().replace("-", "")[:8]
    assert host == socket.gethostname() and ns == str(os.stat("/proc/self/ns/pid").st_ino) and pid == str(os.getpid())
    unique = owner_id(unique=True)
    base, token = unique.rsplit(":", 1)
    assert base == owner_id() and len(token) == 8 and owner_id(unique=True) == unique  # stable per process
