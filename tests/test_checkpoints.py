"""Checkpoints: a run interrupted anywhere resumes from its last one and ends bit for bit as if never stopped.

Expectations come from the same runs trained uninterrupted in the same test (same machine), never from
recorded numbers. The kill -9 tests use real worker processes and record the compute each kill lost in
``test-output/reliability.txt``.
"""

import itertools
import logging
import os
import signal
import subprocess
import sys
import time

import pytest
from sqlalchemy import func, select

from wqe.rl import checkpoint as ck
from wqe.rl.config import TrainConfig
from wqe.rl.trainer import Checkpointing, train_runs
from wqe.store.engine import make_engine, sessions
from wqe.store.models import EpisodeReturn, Run, Study, TestPoint
from wqe.study import worker

import helpers
from helpers import SUBPROCESS_ENV, small_member
from test_reliability import record

#: Two runs of one ensemble (they pack together), long enough for several checkpoints a second apart.
SPEC = """
description = "checkpoint test"
envs = ["{env}"]
aggregations = ["softmax_tderror", "average"]
modes = ["online"]
runs = 1
steps = {steps}
test_interval = 2
metric_window = 2
{extra}

[members]
source = "inline"
defaults = {{ hidden1 = 8, hidden2 = 8, observation_steps = 100 }}
[members.groups]
pair = [{{ learning_rate = 1e-3 }}, {{ activation = "softmax", reward_scale = 1.0 }}]
"""


KEY = b"k" * 32  # a test key (a study's is 32 random bytes kept in the database)


def same(a, b):
    """Curves, W trace, action counts, |TD| and performance identical (repr: NaN equals NaN)."""
    return repr(a.episodes) == repr(b.episodes) and repr(a.tests) == repr(b.tests) and a.performance == b.performance


class Killed(Exception):
    pass


def train_and_kill(configs, members, every, kill_at):
    """Train with a checkpoint every ``every`` ticks of a counting clock and 'die' at step ``kill_at``;
    returns the states last saved."""
    saved = {}

    class Die:
        def on_episode(self, rec):
            if rec.step >= kill_at:
                raise Killed

        def on_test(self, point):
            pass

    clock = itertools.count()
    plan = Checkpointing(save=lambda i, st: saved.__setitem__(i, st), every_s=every, clock=lambda: float(next(clock)))
    with pytest.raises(Killed):
        train_runs(configs, members, "cpu", [Die() for _ in configs], checkpointing=plan)
    return saved


def configs(env, steps, precision="fp32", **kw):
    return [TrainConfig(env=env, steps=steps, seed=s, aggregation=a, mode=m, test_interval=1, metric_window=2,
                        precision=precision, **kw)
            for s, a, m in [(3, "softmax_tderror", "online"), (4, "average", "alternate")]]


# ------------------------------------------------------------------------------------------------ files
def test_checkpoint_file_is_checked_and_written_atomically(tmp_path, monkeypatch, caplog):
    import numpy as np
    import torch

    path = tmp_path / "run-1.ckpt"
    state = {"identity": "x", "step": 7, "t": torch.arange(5.0), "a": np.ones(3)}
    n = ck.write(path, state, key=KEY)
    assert n == path.stat().st_size
    back = ck.read(path, key=KEY)
    assert back["step"] == 7 and torch.equal(back["t"], state["t"]) and np.array_equal(back["a"], state["a"])

    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit flipped in the payload
    path.write_bytes(bytes(data))
    with pytest.raises(ck.CheckpointError, match="corrupt or forged: its HMAC does not match"):
        ck.read(path, key=KEY)
    path.write_bytes(bytes(data[: len(data) // 3]))  # cut short
    with pytest.raises(ck.CheckpointError, match="corrupt"):
        ck.read(path, key=KEY)
    path.write_bytes(b"PK\x03\x04 something else")
    with pytest.raises(ck.CheckpointError, match="not a wqe checkpoint"):
        ck.read(path, key=KEY)
    with caplog.at_level(logging.WARNING):
        assert ck.RunCheckpoint(path, "run 1", key=KEY).load() is None
    assert "run 1: checkpoint" in caplog.text and "restarting it from step 0" in caplog.text
    assert ck.RunCheckpoint(tmp_path / "none.ckpt", key=KEY).load() is None  # no checkpoint: no warning needed

    # A write that dies before its rename leaves the old checkpoint whole and no temporary file behind.
    ck.write(path, state, key=KEY)
    before = path.read_bytes()

    def die(*args):
        raise OSError("disk full")

    monkeypatch.setattr(ck.os, "replace", die)
    with pytest.raises(OSError):
        ck.write(path, {**state, "step": 8}, key=KEY)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["run-1.ckpt"]
    monkeypatch.undo()
    # Another run's checkpoint (a shared folder, a changed spec) is not resumed.
    with caplog.at_level(logging.WARNING):
        assert ck.RunCheckpoint(path, "run 1", key=KEY).load(identity="y") is None
    assert "another run configuration" in caplog.text


class Evil:
    """A pickle that runs code when loaded: it writes the marker file named in ``MARKER``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('ran')",))


def forged_payload(marker):
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"format": 1, "identity": "x", "step": 5, "evil": Evil(marker)}, buf)
    return buf.getvalue()


def test_checkpoints_are_authenticated_before_loading(tmp_path, monkeypatch, caplog):
    import hashlib
    import hmac
    import json

    marker = tmp_path / "marker"
    folder = tmp_path / "root" / "study-1"
    path = folder / "run-1.ckpt"
    genuine = ck.RunCheckpoint(path, "run 1", key=KEY, scope="study-1", run=1)
    state = {"format": 1, "identity": "x", "step": 5}
    genuine.save(state)
    # Folders are created for this user alone; the file too.
    assert [p.stat().st_mode & 0o777 for p in (folder.parent, folder, path)] == [0o700, 0o700, 0o600]
    assert genuine.load("x") == state and ck.header(path)["step"] == 5 and "kkkk" not in repr(genuine)

    payload = forged_payload(marker)
    head = json.dumps({"format": 2, "scope": "study-1", "run": 1, "identity": "x", "step": 5,
                       "payload": len(payload)}).encode() + b"\n"
    old_style = b"WQE-CHECKPOINT 1\n" + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload
    sha_only = ck.MAGIC + head + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload
    other_key = ck.MAGIC + head + hmac.new(b"guess", ck.MAGIC + head + payload, hashlib.sha256).hexdigest().encode() \
        + b"\n" + payload
    for forged, why in ((old_style, "older format"), (sha_only, "HMAC does not match"),
                        (other_key, "HMAC does not match")):
        path.write_bytes(forged)
        with pytest.raises(ck.CheckpointError, match=why):
            ck.read(path, key=KEY, expect={"scope": "study-1", "run": 1})
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            assert genuine.load("x") is None
        assert why in caplog.text and "restarting it from step 0" in caplog.text
        assert not marker.exists()  # never unpickled

    # A file of another run (another run id, study or identity) is refused without reading its payload: cut
    # short, it is still "another run", and nothing is unpickled.
    def no_unpickling(*args, **kwargs):
        raise AssertionError("a foreign checkpoint was unpickled")

    for scope, run, identity in (("study-1", 2, "x"), ("study-9", 1, "x"), ("study-1", 1, "y")):
        ck.RunCheckpoint(path, key=KEY, scope=scope, run=run).save({**state, "identity": identity})
        path.write_bytes(path.read_bytes()[:-10])
        monkeypatch.setattr(ck.torch, "load", no_unpickling)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            assert genuine.load("x") is None
        assert "belongs to another run configuration" in caplog.text
        monkeypatch.undo()

    # A file or folder another user may write (or owns) is refused; the genuine file loads again once private.
    genuine.save(state)
    for target, mode, what in ((path, 0o620, "file"), (folder, 0o770, "folder"), (folder, 0o757, "folder")):
        target.chmod(mode)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            assert genuine.load("x") is None
        assert f"checkpoint {what} {target} is writable by other users" in caplog.text
        target.chmod(0o600 if target == path else 0o700)
    assert genuine.load("x") == state
    real = os.getuid()
    monkeypatch.setattr(ck.os, "getuid", lambda: real + 1)
    with pytest.raises(ck.CheckpointError, match="owned by another user"):
        ck.read(path, key=KEY)
    monkeypatch.undo()
    assert genuine.load("x") == state


def test_a_forged_checkpoint_in_the_folder_restarts_its_run_clean(sqlite_url, tmp_path, caplog, monkeypatch):
    # The attack as it would go: the folder's name follows from /api/studies, a file is written there naming the
    # run, and the run is reclaimed. The file is refused (it has no valid HMAC) and its run trains from step 0.
    import json

    from wqe.rl.config import MemberConfig
    from wqe.rl.state import run_identity
    from wqe.store.models import Member

    monkeypatch.delenv("WQE_CHECKPOINT_KEY", raising=False)
    marker = tmp_path / "marker"
    sid = helpers.new_study(sqlite_url, SPEC.format(env="pendulum", steps=200, extra=""))
    with sessions(make_engine(sqlite_url))() as s:
        study = s.get(Study, sid)
        assert len(study.checkpoint_key) == 32
        scope = worker.checkpoint_scope(study.name, study.created_at)
        runs = s.scalars(select(Run).where(Run.study_id == sid).order_by(Run.id)).all()
        members = [MemberConfig(**m.config) for m in s.scalars(
            select(Member).where(Member.ensemble_id == runs[0].ensemble_id).order_by(Member.position))]
        targets = [(r.id, run_identity(TrainConfig(**r.config), members)) for r in runs]
    folder = tmp_path / "ckpt"
    (folder / scope).mkdir(parents=True)
    payload = forged_payload(marker)
    for run_id, identity in targets:
        head = json.dumps({"format": 2, "scope": scope, "run": run_id, "identity": identity, "step": 100,
                           "payload": len(payload)}).encode() + b"\n"
        (folder / scope / f"run-{run_id}.ckpt").write_bytes(ck.MAGIC + head + b"0" * 64 + b"\n" + payload)
    with caplog.at_level(logging.WARNING):
        assert worker.work(sqlite_url, [sid], pack=2, checkpoints=worker.CheckpointSettings(str(folder), 600.0)) == 2
    assert not marker.exists()
    assert caplog.text.count("is corrupt or forged: its HMAC does not match") == 2
    with sessions(make_engine(sqlite_url))() as s:
        assert {r.status for r in s.scalars(select(Run).where(Run.study_id == sid))} == {"done"}


# ----------------------------------------------------------------------------------------- in-process
# bf16 runs 500 steps: where bf16 is emulated (AVX2-only CPUs) its products are several times slower.
@pytest.mark.parametrize("case, steps, every, kill_at", [("mixed algorithms", 800, 300, 750),
                                                         ("across ensembles bf16", 500, 200, 450)])
def test_resume_is_bit_exact_together_and_in_other_packs(case, steps, every, kill_at):
    # Mid-episode, mid-pack: resumed as the same pack and each run alone, every run ends exactly as the
    # uninterrupted pack's, whose rows are themselves equal to a run trained alone (test_pack.py).
    if case == "mixed algorithms":
        ms = [small_member(algo="td3"), small_member(algo="sac"), small_member()]
        members, cfgs = [ms, ms], configs("pendulum", steps)
    else:
        members = [[small_member(hidden1=12), small_member(lr_critic=3e-4), small_member(reward_scale=1.0)],
                   [small_member(hidden1=12), small_member(hidden2=8), small_member(reward_scale=1.0)]]
        cfgs = configs("pendulum", steps, precision="bf16")
    full = train_runs(cfgs, members, "cpu")
    saved = train_and_kill(cfgs, members, every=every, kill_at=kill_at)
    step = {st["step"] for st in saved.values()}
    assert len(step) == 1 and 200 < step.pop() < kill_at  # saved after training began, mid-episode
    together = train_runs(cfgs, members, "cpu", checkpointing=Checkpointing(resume=[saved[0], saved[1]]))
    alone = [train_runs([c], [m], "cpu", checkpointing=Checkpointing(resume=[saved[i]]))[0]
             for i, (c, m) in enumerate(zip(cfgs, members))]
    for f, t, a in zip(full, together, alone):
        assert same(f, t) and same(f, a)
        assert len(f.tests) == steps // 100 + 1 and f.steps == t.steps == a.steps == steps  # 100-step episodes


def test_resume_refuses_what_does_not_fit():
    ms = [small_member(), small_member(lr_actor=3e-4)]
    cfgs = configs("pendulum", 600)
    saved = train_and_kill(cfgs, [ms, ms], every=250, kill_at=500)
    with pytest.raises(ValueError, match="all its runs from checkpoints, or none"):
        train_runs(cfgs, [ms, ms], "cpu", checkpointing=Checkpointing(resume=[saved[0], None]))
    with pytest.raises(ValueError, match="another run configuration"):  # run 1's state for run 0
        train_runs(cfgs[:1], [ms], "cpu", checkpointing=Checkpointing(resume=[saved[1]]))
    other = {**saved[1], "step": saved[1]["step"] - 1}
    with pytest.raises(ValueError, match="same step"):
        train_runs(cfgs, [ms, ms], "cpu", checkpointing=Checkpointing(resume=[saved[0], other]))


def test_an_auto_run_resumes_in_the_precision_it_started_in(monkeypatch, tmp_path):
    # "auto" chose bf16 where the run started; the machine it resumes on would choose fp32 (another machine, or
    # a cleared cache): it goes on in bf16, bit for bit the uninterrupted run, and keeps saying so.
    from wqe.rl import precision, trainer

    monkeypatch.setenv("WQE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(precision, "decisions", {})
    monkeypatch.setattr(precision, "native_bf16", lambda device: True)
    monkeypatch.setattr(trainer, "pilot_seconds", lambda *a, **k: {"fp32": 1.0, "bf16": 0.5})
    ms = [small_member(), small_member(lr_actor=3e-4)]
    cfgs = configs("pendulum", 600, precision="auto")
    full = train_runs(cfgs, [ms, ms], "cpu")
    saved = train_and_kill(cfgs, [ms, ms], every=250, kill_at=500)
    assert [r.precision for r in full] == ["bf16", "bf16"] and {st["precision"] for st in saved.values()} == {"bf16"}
    monkeypatch.setattr(precision, "decisions", {})
    monkeypatch.setattr(precision, "native_bf16", lambda device: False)  # here auto is fp32
    resumed = train_runs(cfgs, [ms, ms], "cpu", checkpointing=Checkpointing(resume=[saved[0], saved[1]]))
    assert all(same(f, r) for f, r in zip(full, resumed)) and [r.precision for r in resumed] == ["bf16", "bf16"]
    fresh = train_runs(cfgs, [ms, ms], "cpu")
    assert [r.precision for r in fresh] == ["fp32", "fp32"] and not same(fresh[0], full[0])
    with pytest.raises(ValueError, match="one precision"):  # saved in two precisions: not one pack
        train_runs(cfgs, [ms, ms], "cpu", checkpointing=Checkpointing(resume=[saved[0], {**saved[1],
                                                                                       "precision": "fp32"}]))


def test_runs_saved_in_different_precisions_resume_in_separate_packs(sqlite_url, tmp_path, monkeypatch):
    # Two auto runs of one pack, checkpointed at one step by machines that resolved auto differently: a worker
    # trains them as two packs, each in its own precision (one pack would have to change one run's).
    from wqe.study import queue
    from wqe.study.worker import resume

    helpers.new_study(sqlite_url, SPEC.format(env="pendulum", steps=300, extra='precision = "auto"'))
    S = sessions(make_engine(sqlite_url))
    with S() as s:
        claims = queue.claim_pack(s, "me:1", None, 2)
        s.commit()
    assert len(claims) == 2
    saved = {c.run_id: {"step": 100, "precision": p, "wall_seconds": 0.0,
                        "curves": {"episodes": [], "tests": []}} for c, p in zip(claims, ("bf16", "fp32"))}
    monkeypatch.setattr(resume, "usable", lambda f, cfg, ms: saved[int(f.path.stem.split("-")[1])])
    parts = resume.prepare(S, claims, "me:1", worker.CheckpointSettings(str(tmp_path / "ckpt"), 1.0))
    assert sorted([saved[c.run_id]["precision"] for c in part.claims] for part in parts) == [["bf16"], ["fp32"]]
    same_precision = {c.run_id: {**saved[c.run_id], "precision": "bf16"} for c in claims}
    monkeypatch.setattr(resume, "usable", lambda f, cfg, ms: same_precision[int(f.path.stem.split("-")[1])])
    assert [len(p.claims) for p in resume.prepare(S, claims, "me:1", worker.CheckpointSettings(
        str(tmp_path / "ckpt"), 1.0))] == [2]


def test_a_stop_request_checkpoints_that_step_then_interrupts():
    # What a worker does on Ctrl-C: the pack saves every run at the step it is in, then stops; nothing is lost.
    ms = [small_member(), small_member(lr_actor=3e-4)]
    cfgs = configs("pendulum", 600)
    full = train_runs(cfgs, [ms, ms], "cpu")
    saved, calls = {}, itertools.count(1)
    plan = Checkpointing(save=lambda i, st: saved.__setitem__(i, st), every_s=1e9, stop=lambda: next(calls) >= 450)
    with pytest.raises(KeyboardInterrupt):
        train_runs(cfgs, [ms, ms], "cpu", checkpointing=plan)
    assert {st["step"] for st in saved.values()} == {450} and sorted(saved) == [0, 1]
    resumed = train_runs(cfgs, [ms, ms], "cpu", checkpointing=Checkpointing(resume=[saved[0], saved[1]]))
    assert all(same(f, r) for f, r in zip(full, resumed))


# ----------------------------------------------------------------------------------------- kill -9
def _points(url, study):
    with sessions(make_engine(url))() as s:
        sid = s.scalar(select(Study.id).where(Study.name == study))
        out = []
        for r in s.scalars(select(Run).where(Run.study_id == sid).order_by(Run.id)):
            eps = [(e.episode, e.step, e.ret) for e in s.scalars(
                select(EpisodeReturn).where(EpisodeReturn.run_id == r.id).order_by(EpisodeReturn.episode))]
            tests = [(t.idx, t.step, t.episode, t.ret, t.weights, t.choices, t.mean_abs_td) for t in s.scalars(
                select(TestPoint).where(TestPoint.run_id == r.id).order_by(TestPoint.idx))]
            out.append((r.status, r.performance, eps, tests))
        return out


def kill_and_resume(url, tmp_path, env, steps, capsys, caplog, extra="", kill_after=600):
    """Three studies of one spec: 'ref' uninterrupted; 'a' killed by kill -9 of its worker (a pack of 2) after
    a checkpoint, then resumed by a worker that trains one run at a time (another pack than before); 'b'
    given copies of a's checkpoints, one corrupted, one whole but ahead of b's stored points (as if another
    database's), which must both restart their runs clean."""
    spec = SPEC.format(env=env, steps=steps, extra=extra)
    ids = {name: helpers.new_study(url, spec, name) for name in ("ref", "a", "b")}
    worker.work(url, [ids["ref"]], pack=2, checkpoints=worker.CheckpointSettings(None, 0.0))
    folders = {name: tmp_path / f"ckpt-{name}" for name in ("a", "b")}
    p = subprocess.Popen([sys.executable, "-m", "wqe.cli", "worker", "--db", url, "--study", "a", "--pack", "2",
                          "--checkpoint-every", "1", "--checkpoint-dir", str(folders["a"])],
                         env=SUBPROCESS_ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 600
        # Both runs of the pack have saved, well into training (the random phase is 100 steps).
        while len(files := sorted(folders["a"].rglob("run-*.ckpt"))) < 2 or ck.header(files[0])["step"] < kill_after:
            assert p.poll() is None, p.communicate()[1]
            assert time.time() < deadline, "no checkpoint was written"
            time.sleep(0.1)
        time.sleep(0.6)  # between two checkpoints
        assert p.poll() is None, "the run finished before it could be killed"
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    finally:
        if p.poll() is None:
            p.kill()
    killed_at = time.time()
    files = sorted(folders["a"].rglob("run-*.ckpt"))
    seconds, step = killed_at - max(f.stat().st_mtime for f in files), ck.header(files[0])["step"]
    with sessions(make_engine(url))() as s:  # the killed attempt left points past its checkpoint behind
        a_runs = s.scalars(select(Run.id).where(Run.study_id == ids["a"]).order_by(Run.id)).all()
        b_runs = s.scalars(select(Run.id).where(Run.study_id == ids["b"]).order_by(Run.id)).all()
        stored = s.scalar(select(func.max(EpisodeReturn.step)).where(EpisodeReturn.run_id.in_(a_runs)))
        a_key, b_study = s.get(Study, ids["a"]).checkpoint_key, s.get(Study, ids["b"])
        scope_b = worker.checkpoint_scope(b_study.name, b_study.created_at)
    for k, (ra, rb, fa) in enumerate(zip(a_runs, b_runs, files)):
        assert fa.name == f"run-{ra}.ckpt"
        # Signed again as b's (a's file itself is refused there: test_checkpoints_are_authenticated_before_loading).
        fb = ck.RunCheckpoint(folders["b"] / scope_b / f"run-{rb}.ckpt", key=b_study.checkpoint_key, scope=scope_b,
                              run=rb)
        fb.save(ck.read(fa, key=a_key))
        if k == 0:  # corrupted
            data = bytearray(fb.path.read_bytes())
            data[len(data) // 2] ^= 0xFF
            fb.path.write_bytes(bytes(data))
        # else whole, and b's run has the same config: but b's database lacks the points it covers
    with caplog.at_level(logging.INFO):
        for name in ("a", "b"):
            worker.work(url, [ids[name]], pack=1, checkpoints=worker.CheckpointSettings(str(folders[name]), 1.0))
    ref, a, b = (_points(url, n) for n in ("ref", "a", "b"))
    assert all(r[0] == "done" for r in ref) and len(ref) == 2
    assert a == ref and b == ref  # curves, W traces, action counts, |TD| and performance, bit for bit
    assert caplog.text.count("resumes from its checkpoint at step") == 2
    assert caplog.text.count("is corrupt or forged: its HMAC does not match") == 1
    assert caplog.text.count("is ahead of the points the database holds; restarting it from step 0") == 1
    assert not list(folders["a"].glob("*")) and not list(folders["b"].glob("*"))  # removed when done
    record(capsys, f"kill -9 with checkpoints ({env}): worker of a 2-run pack killed {seconds:.1f} s after its "
                   f"last checkpoint (interval 1 s; checkpoint at step {step}, points stored to step {stored}, of "
                   f"{steps}); resumed one run per pack: curves, W and performance identical to the uninterrupted "
                   f"runs; compute lost {seconds:.1f} s per run; a corrupted checkpoint and one ahead of the "
                   f"database restarted their runs clean (identical too)")
    return seconds


def test_kill_9_resumes_bit_exact_and_corrupt_checkpoint_restarts(sqlite_url, tmp_path, capsys, caplog):
    seconds = kill_and_resume(sqlite_url, tmp_path, "pendulum", 900, capsys, caplog, kill_after=400)
    assert seconds < 30  # an interval at most, plus a loaded machine's delays


@pytest.mark.slow
def test_kill_9_resumes_bit_exact_on_mujoco(sqlite_url, tmp_path, capsys, caplog):
    kill_and_resume(sqlite_url, tmp_path, "halfcheetah", 2500, capsys, caplog, extra="test_steps = 500",
                    kill_after=1200)


def test_resume_keeps_only_points_the_database_holds(sqlite_url):
    from wqe.study import queue

    helpers.new_study(sqlite_url, SPEC.format(env="pendulum", steps=300, extra=""))
    S = sessions(make_engine(sqlite_url))
    with S() as s:
        c = queue.claim(s, "me:1")
        for e in (1, 2, 3):
            s.execute(EpisodeReturn.__table__.insert().values(run_id=c.run_id, episode=e, step=100 * e, ret=-1.0))
        for i in (0, 1, 2):
            s.execute(TestPoint.__table__.insert().values(run_id=c.run_id, idx=i, step=100 * i, episode=i, ret=-1.0,
                                                          weights=[], choices=[], mean_abs_td=[]))
        s.commit()
        assert queue.resume_at(s, c, "me:1", episodes=2, tests=2, step=200) is True  # points past it go
        eps = s.scalars(select(EpisodeReturn.episode).where(EpisodeReturn.run_id == c.run_id)).all()
        idx = s.scalars(select(TestPoint.idx).where(TestPoint.run_id == c.run_id)).all()
        assert sorted(eps) == [1, 2] and sorted(idx) == [0, 1] and s.get(Run, c.run_id).progress_step == 200
        # A checkpoint that covers more than is stored (another database's, a host that saved later than the
        # points it wrote): every point goes and the caller starts clean.
        assert queue.resume_at(s, c, "me:1", episodes=5, tests=3, step=500) is None
        assert s.scalar(select(func.count()).select_from(EpisodeReturn)) == 0
        assert s.scalar(select(func.count()).select_from(TestPoint)) == 0
        assert s.get(Run, c.run_id).progress_step == 0
        assert queue.resume_at(s, c, "other:2") is False


def test_checkpoint_settings(tmp_path, monkeypatch):
    from wqe.rl.config import ConfigError

    monkeypatch.delenv("WQE_CHECKPOINT_DIR", raising=False)
    monkeypatch.delenv("WQE_CHECKPOINT_SECONDS", raising=False)
    url = f"sqlite:///{tmp_path / 'my.db'}"
    st = worker.checkpoint_settings(url)
    assert st.folder == str(tmp_path / "my.db.checkpoints") and st.every_s == 600
    monkeypatch.setenv("WQE_CHECKPOINT_SECONDS", "30")
    monkeypatch.setenv("WQE_CHECKPOINT_DIR", str(tmp_path / "shared"))
    assert worker.checkpoint_settings(url) == worker.CheckpointSettings(str(tmp_path / "shared"), 30.0)
    assert worker.checkpoint_settings(url, str(tmp_path / "x"), 5).folder == str(tmp_path / "x")
    assert worker.checkpoint_settings(url, every_s=0).folder is None  # 0: off
    monkeypatch.delenv("WQE_CHECKPOINT_KEY", raising=False)
    assert worker.checkpoint_key(b"own") == b"own"  # a study's own key, unless one key is set for all
    monkeypatch.setenv("WQE_CHECKPOINT_KEY", "one key for every study")
    assert worker.checkpoint_key(b"own") == b"one key for every study"
    monkeypatch.setenv("WQE_CHECKPOINT_SECONDS", "soon")
    with pytest.raises(ConfigError, match="not a number of seconds"):
        worker.checkpoint_settings(url)
    assert "postgresql-db.example-5432-wqe" in worker.default_checkpoint_folder(
        "postgresql+psycopg://u@db.example:5432/wqe")
    from datetime import datetime, timedelta, timezone

    # A study's checkpoints live in a folder of their own: two databases sharing one folder, or a database
    # recreated with the same study, never meet each other's files.
    t = datetime(2026, 12, 16, 9, 0, tzinfo=timezone.utc)
    assert worker.checkpoint_scope("s", t) == worker.checkpoint_scope("s", t.replace(tzinfo=None))
    assert len({worker.checkpoint_scope("s", t), worker.checkpoint_scope("s", t + timedelta(microseconds=1)),
                worker.checkpoint_scope("t", t)}) == 3
    out = subprocess.run([sys.executable, "-m", "wqe.cli", "worker", "--db", url, "--checkpoint-every", "-1"],
                         env=SUBPROCESS_ENV, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_the_migration_gives_existing_studies_keys_of_their_own(tmp_path):
    from alembic import command
    from sqlalchemy import text

    from wqe.store.engine import alembic_config, check_schema, upgrade

    engine = make_engine(f"sqlite:///{tmp_path / 'old.db'}")
    command.upgrade(alembic_config(engine), "0003")
    with engine.begin() as conn:
        for name in ("a", "b"):
            conn.execute(text("INSERT INTO wqe_studies (name, spec_name, spec_text, spec, overrides, created_at) "
                              "VALUES (:n, 'x', '', '{}', '{}', '2026-01-01 00:00:00')"), {"n": name})
    upgrade(engine)
    check_schema(engine)
    with sessions(engine)() as s:
        keys = s.scalars(select(Study.checkpoint_key).order_by(Study.id)).all()
    assert len(keys) == 2 and all(len(k) == 32 for k in keys) and keys[0] != keys[1]
