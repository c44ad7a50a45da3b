"""Training claimed runs as one lockstep pack, and recording each run done, pruned or failed."""

from __future__ import annotations

import logging
import math
import threading
import traceback
from typing import Any, Callable

from sqlalchemy.orm import Session

from wqe.envs import EnvError
from wqe.rl.checkpoint import RunCheckpoint
from wqe.rl.config import ConfigError
from wqe.study import queue, tuning
from wqe.study.heartbeat import Heartbeat
from wqe.study.lease import LEASE_SECONDS
from wqe.study.txn import transaction
from wqe.study.worker.resume import Part, prepare
from wqe.study.worker.settings import CheckpointSettings
from wqe.study.worker.signals import ctrl_c_checkpoints, interrupts_deferred
from wqe.study.worker.writer import RunGuard, StoreWriter

log = logging.getLogger(__name__)


def run_heartbeat(session_factory: Callable[[], Session], claims: list[queue.Claim], worker: str) -> Heartbeat:
    """A heartbeat renewing the claims' leases every quarter lease (not started)."""
    renewals = {c.run_id: (lambda s, c=c: queue.renew(s, c, worker)) for c in claims}
    return Heartbeat(session_factory, renewals, LEASE_SECONDS / 4, what="run")


def train_claimed(session_factory: Callable[[], Session], claims: queue.Claim | list[queue.Claim], worker: str,
                  device: str = "cpu", checkpoints: CheckpointSettings | None = None,
                  stop: threading.Event | None = None) -> None:
    """Train claimed runs as one lockstep pack and record each done or failed (with its error). With
    ``checkpoints``, runs save their state periodically and resume from a saved one (:func:`prepare`);
    ``stop`` set (or Ctrl-C) makes the pack checkpoint and raise KeyboardInterrupt."""
    claims = [claims] if isinstance(claims, queue.Claim) else list(claims)
    checkpoints = checkpoints or CheckpointSettings(None, 0.0)
    beat = run_heartbeat(session_factory, claims, worker)
    beat.start()
    try:
        try:
            parts = prepare(session_factory, claims, worker, checkpoints)
        except Exception as err:  # noqa: BLE001 - an unloadable config fails its runs, the queue goes on
            fail_all(session_factory, claims, [None] * len(claims), worker, err)
            return
        # Runs resume together only from one step: a pack whose runs were saved at different points (or some
        # not at all) trains as one pack per step, one after the other, each bit-exact.
        while parts:
            train_part(session_factory, parts.pop(0), worker, device, beat, checkpoints, stop)
    finally:
        beat.stop.set()


def train_part(session_factory: Callable[[], Session], part: Part, worker: str, device: str, beat: Heartbeat,
               checkpoints: CheckpointSettings, external: threading.Event | None = None) -> None:
    """Train one part of a pack (runs resuming from one step) and record its runs; KeyboardInterrupt if stopped."""
    from wqe.rl.trainer import Checkpointing, train_runs

    claims, files = part.claims, part.files
    watches = transaction(session_factory, _watches, part, what="loading the tuning trials")
    guards = [RunGuard(StoreWriter(session_factory, c, worker, beat, n_tests=tests, step=step), watches.get(c.run_id))
              for c, (_, tests, step) in zip(claims, part.kept)]
    resume = part.states if part.states[0] is not None else None
    part.states = []  # the trainer drops the loaded states once restored: a replay buffer can be 168 MB
    try:
        with ctrl_c_checkpoints(bool(checkpoints.folder), external) as stop:
            plan = Checkpointing(save=(lambda i, state: files[i].save(state)) if checkpoints.folder else None,
                                 every_s=checkpoints.every_s or 1.0, resume=resume, stop=stop)
            del resume
            results = train_runs(part.cfgs, part.members, device=device, callbacks=guards, checkpointing=plan)
            interrupted = stop is not None and stop()  # asked in the pack's last step: record it, then stop
        for g in guards:
            g.flush()
    except Exception as err:  # noqa: BLE001 - a pack that raises is recorded as failed, the queue goes on
        fail_all(session_factory, claims, guards, worker, err)
        remove_files([f for f, g in zip(files, guards) if not g.lost])  # a lost run's file is its new owner's
        return
    for c, g, res in zip(claims, guards, results):
        if not g.lost:
            record(session_factory, c, worker, res, g.stop_error)
    remove_files([f for f, g in zip(files, guards) if not g.lost])
    if interrupted:
        raise KeyboardInterrupt


def finish(session_factory: Callable[[], Session], c: queue.Claim, worker: str, perf: float | None,
           error: str | None, pruned_at: int | None = None, cost: float | None = None, what: str = "",
           precision: str | None = None) -> None:
    """Record a run's end in one transaction that a Ctrl-C cannot cut in half (it is raised once committed)."""
    with interrupts_deferred():
        transaction(session_factory, queue.finish, c, worker, perf, error, pruned_at, cost, precision,
                    what=what or f"finishing run {c.run_id}")


def record(session_factory: Callable[[], Session], c: queue.Claim, worker: str, res: Any,
           stop_error: str | None) -> None:
    """Record one trained run: failed (its task failed, or its member diverged), pruned, or done."""
    cost = res.compute_seconds  # its share of its packs' process time
    error = res.error or stop_error  # a member that diverged (at the last test too) fails its trial
    if error is not None:  # its task failed mid-run (or its member diverged); its pack-mates trained on
        log.error("run %d failed: %s", c.run_id, error)
        finish(session_factory, c, worker, None, error, None, cost, what="recording a failure",
               precision=res.precision)
        return
    perf = res.performance if math.isfinite(res.performance) else None
    if res.pruned_at is not None:
        log.info("run %d pruned at step %d: performance so far %s", c.run_id, res.pruned_at, perf)
    else:
        log.info("run %d done: performance %s", c.run_id, perf)
    finish(session_factory, c, worker, perf, None, res.pruned_at, cost, precision=res.precision)


def fail_all(session_factory: Callable[[], Session], claims: list[queue.Claim], guards: list[RunGuard | None],
             worker: str, err: Exception) -> None:
    """Record every run of a pack that raised as failed with the error's one line (except runs not ours)."""
    msg = failure_line(err)
    log.error("runs %s failed: %s", [c.run_id for c in claims], msg)
    for c, g in zip(claims, guards):
        if g is None or not g.lost:
            finish(session_factory, c, worker, None, msg, what="recording a failure")


def remove_files(files: list[RunCheckpoint | None]) -> None:
    """Remove the checkpoints of runs that are over (and their study's folder once it is empty)."""
    for f in files:
        if f is not None:
            try:
                f.remove()
            except OSError as err:
                log.warning("%s: its checkpoint %s could not be removed: %s", f.label, f.path, err)
                continue
            try:
                f.path.parent.rmdir()  # the study's folder, once its last run is over
            except OSError:
                pass  # other runs' checkpoints are still in it


def failure_line(err: Exception) -> str:
    """What a failed run records: the error's one line; where it came from, unless it is a task or config error
    (those say what is wrong themselves)."""
    text = str(err).splitlines()[0] if str(err) else ""
    if isinstance(err, (EnvError, ConfigError)):
        return text
    last = traceback.extract_tb(err.__traceback__)[-1]
    return f"{type(err).__name__}: {text} (at {last.filename.rsplit('/', 1)[-1]}:{last.lineno})"


def _watches(s: Session, part: Part) -> dict[int, Any]:
    # The watches of the part's tuning trials (run id -> TrialWatch), each given the test returns its run's
    # checkpoint already holds.
    earlier = {c.run_id: [(t["step"], t["ret"]) for t in st["curves"]["tests"]]
               for c, st in zip(part.claims, part.states) if st is not None}
    return tuning.watches_for(s, [c.run_id for c in part.claims], earlier)
