"""Workers: claim a run, train it, write its curves as it goes, record done or failed; and the local pool.

Each worker process is torch-single-threaded (two 1-thread processes each keep their solo speed here, which
beats one 2-thread process). Curves are written in batches (every few seconds and at every test point), each
batch in one transaction that also renews the lease, so the dashboard sees live progress and a worker that
lost its lease cannot write into a run that another worker restarted.
"""

from __future__ import annotations

import hashlib
import logging
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError, OperationalError

from wqe.envs import EnvError
from wqe.rl.checkpoint import RunCheckpoint
from wqe.rl.config import ConfigError, MemberConfig, TrainConfig, describe_validation_error
from wqe.store.engine import check_schema, database_url, make_engine, sessions
from wqe.store.models import EpisodeReturn, Member, Run, Study, TestPoint
from wqe.logs import configure_from_env
from wqe.study import queue
from wqe.study.errors import LeaseLost

FLUSH_SECONDS = 2.0
#: A worker process stopped by Ctrl-C exits with this code (the shell's 128 + SIGINT).
INTERRUPTED = 130
#: Retrying the database: the first wait, its growth factor, its ceiling, and the total patience.
RETRY_FIRST_S, RETRY_FACTOR, RETRY_MAX_S, RETRY_BUDGET_S = 0.2, 2.0, 5.0, 120.0
T = TypeVar("T")
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CheckpointSettings:
    """Where a worker's runs keep their checkpoints and how often they write them (``folder`` None: off)."""

    folder: str | None
    every_s: float

    def file(self, run_id: int, scope: str) -> RunCheckpoint | None:
        """Run ``run_id``'s checkpoint file in its study's subfolder ``scope`` (None when checkpoints are off)."""
        if self.folder is None:
            return None
        return RunCheckpoint(Path(self.folder) / scope / f"run-{run_id}.ckpt", label=f"run {run_id}")


def checkpoint_scope(study: str, created_at: datetime) -> str:
    """The subfolder of a study's checkpoints: its name and creation time digested, so that databases sharing
    one folder (a cluster path, a recreated SQLite file) never read or remove each other's files."""
    aware = created_at if created_at.tzinfo else created_at.replace(tzinfo=timezone.utc)  # stored as UTC
    stamp = aware.astimezone(timezone.utc).isoformat()
    return "study-" + hashlib.sha256(f"{study}\n{stamp}".encode()).hexdigest()[:16]


def default_checkpoint_folder(url: str | None) -> str | None:
    """Beside an SQLite file (``wqe.db`` -> ``wqe.db.checkpoints/``); for a server database a folder of this
    host's cache, named after the database (set a shared path on a cluster); None for an in-memory SQLite."""
    parsed = make_url(database_url(url))
    if parsed.get_backend_name() == "sqlite":
        db = parsed.database
        if not db or db == ":memory:" or db.startswith("file:"):
            return None
        return str(Path(db).expanduser().resolve().with_name(Path(db).name + ".checkpoints"))
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    name = "-".join(str(x) for x in (parsed.get_backend_name(), parsed.host or "local", parsed.port or "",
                                      parsed.database or "") if x != "")
    return str(cache / "wqe" / "checkpoints" / name.replace("/", "_"))


def checkpoint_settings(url: str | None, folder: str | None = None, every_s: float | None = None) -> CheckpointSettings:
    """The settings a worker uses: the arguments, else ``WQE_CHECKPOINT_DIR`` / ``WQE_CHECKPOINT_SECONDS``,
    else :func:`default_checkpoint_folder` and every 600 s. An interval of 0 turns checkpoints off."""
    from wqe.rl.trainer import CHECKPOINT_SECONDS

    if every_s is None:
        raw = os.environ.get("WQE_CHECKPOINT_SECONDS")
        try:
            every_s = float(raw) if raw else CHECKPOINT_SECONDS
        except ValueError:
            raise ConfigError(f"WQE_CHECKPOINT_SECONDS={raw!r} is not a number of seconds") from None
    if not every_s >= 0:
        raise ConfigError(f"the checkpoint interval must be 0 (off) or more seconds, got {every_s}")
    folder = folder or os.environ.get("WQE_CHECKPOINT_DIR") or default_checkpoint_folder(url)
    return CheckpointSettings(folder if every_s > 0 else None, float(every_s))


def _finite(values: list[float]) -> list[float | None]:
    # JSON has no NaN (PostgreSQL rejects it): a diverged critic's |TD| is stored as null.
    return [v if isinstance(v, (int, float)) and math.isfinite(v) else None for v in values]


def with_retry(fn: Callable[[], T], what: str, budget_s: float = RETRY_BUDGET_S) -> T:
    """Call ``fn``, retrying with exponential backoff while the database is unavailable or locked."""
    delay, waited = RETRY_FIRST_S, 0.0
    while True:
        try:
            return fn()
        except (OperationalError, DBAPIError) as err:
            first = str(err).splitlines()[0]
            if waited >= budget_s:
                log.error("%s: giving up after %.0f s: %s", what, waited, first)
                raise RuntimeError(f"{what}: database unavailable for {waited:.0f} s: {first}") from None
            log.warning("%s: database unavailable (%s); retrying in %.1f s", what, first, delay)
            time.sleep(delay)
            waited += delay
            delay = min(delay * RETRY_FACTOR, RETRY_MAX_S)


class StoreWriter:
    """Trainer callback that batches a run's episodes and test points into the store."""

    def __init__(self, session_factory, claim: queue.Claim, worker: str, beat: "Heartbeat | None" = None,
                 n_tests: int = 0, step: int = 0) -> None:
        self.session_factory, self.claim, self.worker, self.beat = session_factory, claim, worker, beat
        self.episodes: list[EpisodeReturn] = []
        self.tests: list[TestPoint] = []
        self.n_tests = n_tests  # test points already stored (a resumed run goes on from its checkpoint's)
        self.step = step
        self.last_flush = time.monotonic()

    def on_episode(self, rec: Any) -> None:
        self.episodes.append(EpisodeReturn(run_id=self.claim.run_id, episode=rec.episode, step=rec.step, ret=rec.ret))
        self.step = rec.step
        if time.monotonic() - self.last_flush > FLUSH_SECONDS:
            self.flush()

    def on_test(self, p: Any) -> None:
        self.tests.append(TestPoint(run_id=self.claim.run_id, idx=self.n_tests, step=p.step, episode=p.episode,
                                    ret=p.ret, weights=_finite(p.weights), choices=list(p.choices),
                                    mean_abs_td=_finite(p.mean_abs_td)))
        self.n_tests += 1
        self.flush()

    def flush(self) -> None:
        """Write what is buffered and renew the lease, in one transaction."""
        if self.beat is not None and self.claim.run_id in self.beat.lost_runs:
            raise LeaseLost(f"run {self.claim.run_id}: lease lost")

        def write() -> None:
            with self.session_factory() as s:
                if not queue.renew(s, self.claim, self.worker, self.step):
                    s.rollback()
                    raise LeaseLost(f"run {self.claim.run_id}: lease lost")
                s.add_all([*self.episodes, *self.tests])
                s.commit()
        with_retry(write, f"writing run {self.claim.run_id}")
        # Fresh objects next time: the committed ones stay attached to their closed session.
        self.episodes, self.tests = [], []
        self.last_flush = time.monotonic()


class Heartbeat(threading.Thread):
    """Renews the leases of a pack's claims every quarter lease while it trains, even inside a long episode."""

    def __init__(self, session_factory, claims: list[queue.Claim], worker: str) -> None:
        super().__init__(daemon=True)
        self.session_factory, self.claims, self.worker = session_factory, claims, worker
        self.stop = threading.Event()
        self.lost_runs: set[int] = set()

    def run(self) -> None:
        while not self.stop.wait(queue.LEASE_SECONDS / 4):
            try:
                with self.session_factory() as s:
                    for c in self.claims:
                        if c.run_id not in self.lost_runs and not queue.renew(s, c, self.worker):
                            log.warning("run %d: lease lost (another worker owns it now); stopping its writes",
                                        c.run_id)
                            self.lost_runs.add(c.run_id)
                    s.commit()
                if len(self.lost_runs) == len(self.claims):
                    return
            except (OperationalError, DBAPIError) as err:
                log.warning("heartbeat: database unavailable (%s); trying again next beat",
                            str(err).splitlines()[0])
                continue  # the database is briefly away: try again next beat; the lease has slack


class _RunGuard:
    """One run's writer inside a pack: a lost lease silences this run only; its pack-mates go on. A tuning
    trial also reports to its watch after each test point (``stop_run``: its pruner stopped it, or its member
    diverged: ``stop_error``)."""

    def __init__(self, writer: StoreWriter, watch: Any = None) -> None:
        self.writer, self.watch = writer, watch
        self.lost = False

    @property
    def stop_run(self) -> bool:
        """Whether the run's watch asked to stop it (the trainer checks after each test point)."""
        return self.watch is not None and self.watch.stop_run

    @property
    def stop_error(self) -> str | None:
        """Why the run failed, if its watch stopped it as failed (a diverged member)."""
        return self.watch.stop_error if self.watch is not None else None

    def _call(self, fn: Callable[[], None]) -> None:
        if self.lost:
            return
        try:
            fn()
        except LeaseLost:
            self.lost = True

    def on_episode(self, rec: Any) -> None:
        self._call(lambda: self.writer.on_episode(rec))

    def on_test(self, p: Any) -> None:
        self._call(lambda: self.writer.on_test(p))
        if self.watch is not None and not self.lost:
            self.watch.on_test(p)

    def flush(self) -> None:
        """Write what is left (unless the lease was lost)."""
        self._call(self.writer.flush)

    def on_checkpoint(self) -> bool:
        """Store everything so far before the run's checkpoint is written; False if the run is not ours."""
        self.flush()
        return not self.lost


def train_claimed(session_factory, claims: queue.Claim | list[queue.Claim], worker: str, device: str = "cpu",
                  checkpoints: CheckpointSettings | None = None, stop: threading.Event | None = None) -> None:
    """Train claimed runs as one lockstep pack and record each done or failed (with its error). With
    ``checkpoints``, runs save their state periodically and resume from a saved one (:func:`_prepare`);
    ``stop`` set (or Ctrl-C) makes the pack checkpoint and raise KeyboardInterrupt."""
    claims = [claims] if isinstance(claims, queue.Claim) else list(claims)
    checkpoints = checkpoints or CheckpointSettings(None, 0.0)
    beat = Heartbeat(session_factory, claims, worker)
    beat.start()
    try:
        try:
            parts = _prepare(session_factory, claims, worker, checkpoints)
        except Exception as err:  # noqa: BLE001 - an unloadable config fails its runs, the queue goes on
            _fail_all(session_factory, claims, [None] * len(claims), worker, err)
            return
        # Runs resume together only from one step: a pack whose runs were saved at different points (or some
        # not at all) trains as one pack per step, one after the other, each bit-exact.
        while parts:
            _train_claimed(session_factory, parts.pop(0), worker, device, beat, checkpoints, stop)
    finally:
        beat.stop.set()


@dataclass
class _Part:
    """Claimed runs that train as one pack: each with its config, members, checkpoint file and saved state."""

    claims: list[queue.Claim]
    cfgs: list[TrainConfig]
    members: list[list[MemberConfig]]
    files: list[RunCheckpoint | None]
    states: list[dict[str, Any] | None]
    kept: list[tuple[int, int, int]]  # (episodes, test points, step) each run's checkpoint covers


def _usable(f: RunCheckpoint | None, cfg: TrainConfig, members: list[MemberConfig]) -> dict[str, Any] | None:
    """The checkpoint's state if it is whole and this run's, else None (logged as a clean restart)."""
    from wqe.rl.state import STATE_FORMAT, STATE_KEYS, run_identity

    if f is None:
        return None
    state = f.load(run_identity(cfg, members))
    if state is not None and (state.get("format") != STATE_FORMAT or not STATE_KEYS <= state.keys()):
        log.warning("%s: checkpoint %s is of another format; restarting it from step 0", f.label, f.path)
        return None
    return state


def _prepare(session_factory, claims: list[queue.Claim], worker: str,
             checkpoints: CheckpointSettings) -> list[_Part]:
    """Load the claimed runs and their checkpoints, set each run's stored points to what its checkpoint covers
    (:func:`queue.resume_at`), and group them by the step they resume from (0: a clean start), latest first.

    A missing, corrupt or foreign checkpoint, or one ahead of what the database holds (another database's
    folder, a host that saved later than the points it stored), means a clean start, logged. A run that is
    no longer ours is left out."""
    cfgs, members, scopes = _load_pack(session_factory, claims)
    by_step: dict[int, _Part] = {}
    for c, cfg, ms, scope in zip(claims, cfgs, members, scopes):
        f = checkpoints.file(c.run_id, scope)
        state = _usable(f, cfg, ms)
        kept = (len(state["curves"]["episodes"]), len(state["curves"]["tests"]), int(state["step"])) if state \
            else (0, 0, 0)
        # Points an earlier attempt stored past the checkpoint (or all, without one) go; the rest stay.
        ours = with_retry(lambda c=c, kept=kept: _in_session(session_factory, queue.resume_at, c, worker, *kept),
                          f"resuming run {c.run_id}")
        if ours is False:
            log.warning("run %d: lease lost before it started; leaving it to its new owner", c.run_id)
            continue
        if ours is None:
            log.warning("run %d: its checkpoint at step %d is ahead of the points the database holds; restarting "
                        "it from step 0", c.run_id, kept[2])
            state = None
        elif state is not None:
            log.info("run %d resumes from its checkpoint at step %d (%.0f s of training kept)", c.run_id,
                     kept[2], state.get("wall_seconds", 0.0))
        if state is None:
            kept = (0, 0, 0)
        part = by_step.setdefault(kept[2], _Part([], [], [], [], [], []))
        for field_, value in zip(("claims", "cfgs", "members", "files", "states", "kept"),
                                 (c, cfg, ms, f, state, kept)):
            getattr(part, field_).append(value)
    return [by_step[k] for k in sorted(by_step, reverse=True)]


def _train_claimed(session_factory, part: _Part, worker: str, device: str, beat: Heartbeat,
                   checkpoints: CheckpointSettings, external: threading.Event | None = None) -> None:
    from wqe.rl.trainer import Checkpointing, train_runs

    claims, files = part.claims, part.files
    watches = with_retry(lambda: _watches(session_factory, part), "loading the tuning trials")
    guards = [_RunGuard(StoreWriter(session_factory, c, worker, beat, n_tests=tests, step=step), watches.get(c.run_id))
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
        _fail_all(session_factory, claims, guards, worker, err)
        _remove([f for f, g in zip(files, guards) if not g.lost])  # a lost run's file is its new owner's
        return
    for c, g, res in zip(claims, guards, results):
        if g.lost:
            continue
        cost = res.compute_seconds  # its share of its packs' process time
        error = res.error or g.stop_error  # a member that diverged (at the last test too) fails its trial
        if error is not None:  # its task failed mid-run (or its member diverged); its pack-mates trained on
            log.error("run %d failed: %s", c.run_id, error)
            with_retry(lambda c=c, e=error, cost=cost: _finish(session_factory, c, worker, None, e, None, cost),
                       "recording a failure")
        else:
            perf = res.performance if math.isfinite(res.performance) else None
            if res.pruned_at is not None:
                log.info("run %d pruned at step %d: performance so far %s", c.run_id, res.pruned_at, perf)
            else:
                log.info("run %d done: performance %s", c.run_id, perf)
            with_retry(lambda c=c, perf=perf, at=res.pruned_at, cost=cost:
                       _finish(session_factory, c, worker, perf, None, at, cost), f"finishing run {c.run_id}")
    _remove([f for f, g in zip(files, guards) if not g.lost])
    if interrupted:
        raise KeyboardInterrupt


def _fail_all(session_factory, claims: list[queue.Claim], guards: list["_RunGuard | None"], worker: str,
              err: Exception) -> None:  # noqa: ANN001
    msg = _failure_line(err)
    log.error("runs %s failed: %s", [c.run_id for c in claims], msg)
    for c, g in zip(claims, guards):
        if g is None or not g.lost:
            with_retry(lambda c=c: _finish(session_factory, c, worker, None, msg), "recording a failure")


def _remove(files: list[RunCheckpoint | None]) -> None:
    # A run that is over needs its checkpoint no more.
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


def _load_pack(session_factory, claims: list[queue.Claim]) -> tuple[list[TrainConfig], list[list[MemberConfig]], list[str]]:  # noqa: ANN001, E501
    """The claimed runs' configs and members (each ensemble's members load once; a pack may hold several), and
    each run's checkpoint scope (its study, as created: a recreated database never meets old checkpoints)."""
    cfgs, members, scopes, by_ensemble = [], [], [], {}
    with session_factory() as s:
        for c in claims:
            run = s.get(Run, c.run_id)
            study = s.get(Study, run.study_id)
            scopes.append(checkpoint_scope(study.name, study.created_at))
            if run.ensemble_id not in by_ensemble:
                by_ensemble[run.ensemble_id] = [MemberConfig(**m.config) for m in s.scalars(
                    select(Member).where(Member.ensemble_id == run.ensemble_id).order_by(Member.position))]
            members.append(by_ensemble[run.ensemble_id])
            try:
                cfgs.append(TrainConfig(**run.config))
            except ValidationError as err:  # e.g. a task this worker cannot import
                raise ConfigError(describe_validation_error(err, "run config")) from None
    return cfgs, members, scopes


def _failure_line(err: Exception) -> str:
    """What a failed run records: the error's one line; where it came from, unless it is a task or config error
    (those say what is wrong themselves)."""
    text = str(err).splitlines()[0] if str(err) else ""
    if isinstance(err, (EnvError, ConfigError)):
        return text
    last = traceback.extract_tb(err.__traceback__)[-1]
    return f"{type(err).__name__}: {text} (at {last.filename.rsplit('/', 1)[-1]}:{last.lineno})"


def _finish(session_factory, claim, worker, perf, error, pruned_at=None, cost=None) -> None:  # noqa: ANN001, N803
    with session_factory() as s:
        queue.finish(s, claim, worker, perf, error, pruned_at, cost)


def _watches(session_factory, part: _Part) -> dict[int, Any]:  # noqa: ANN001
    """The watches of the part's tuning trials (run id -> TrialWatch), each given the test returns its run's
    checkpoint already holds."""
    from wqe.study import tuning

    earlier = {c.run_id: [(t["step"], t["ret"]) for t in st["curves"]["tests"]]
               for c, st in zip(part.claims, part.states) if st is not None}
    with session_factory() as s:
        return tuning.watches_for(s, [c.run_id for c in part.claims], earlier)


@contextmanager
def ctrl_c_checkpoints(enabled: bool = True, external: threading.Event | None = None) -> Iterator[Callable[[], bool] | None]:
    """While a pack trains, a first Ctrl-C (SIGINT) asks it to checkpoint at the end of the current step and
    then stop (KeyboardInterrupt), so that the runs given back lose no training; a second Ctrl-C stops at once.
    ``external`` set asks the same (a worker stopped by its executor, e.g. a Ray actor, which gets no signal).
    Yields the trainer's ``stop`` question (None where neither can ask: no checkpoints, or no ``external``
    and signals cannot be caught: not the main thread, or SIGINT ignored); if the pack ends in the step it
    was asked in, the caller records it and then stops."""
    previous = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None
    if previous is None or previous == signal.SIG_IGN:
        yield external.is_set if external is not None else None
        return
    if not enabled:  # no checkpoints: Ctrl-C stops at once, as it always did
        yield external.is_set if external is not None else None
        return
    asked = threading.Event()

    def first(signum: int, _frame: Any) -> None:
        asked.set()
        log.info("Ctrl-C: saving checkpoints at the end of this step, then stopping (Ctrl-C again: stop now)")
        signal.signal(signal.SIGINT, signal.default_int_handler)

    signal.signal(signal.SIGINT, first)
    try:
        yield (lambda: asked.is_set() or external.is_set()) if external is not None else asked.is_set
    finally:
        signal.signal(signal.SIGINT, previous)


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) back until the block is done, then raise it: a claim that commits is always
    bound to a name the caller can release, and a release is never cut in half."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread receives signals
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            raise KeyboardInterrupt


def work(url: str | None, study_ids: list[int] | None = None, forever: bool = False, device: str = "cpu",
         poll_s: float = 5.0, pack: int = 1, checkpoints: CheckpointSettings | None = None,
         stop: threading.Event | None = None) -> int:
    """Claim and train runs (``pack`` compatible ones at a time, in lockstep) until the queue is empty (or
    forever); returns how many runs this worker ended. Ctrl-C, or ``stop`` set from another thread, gives the
    runs in hand back to the queue after checkpointing them (``checkpoints``: default
    :func:`checkpoint_settings`), and raises KeyboardInterrupt."""
    import torch

    torch.set_num_threads(1)
    checkpoints = checkpoints or checkpoint_settings(url)
    engine = make_engine(url)
    check_schema(engine)
    session_factory = sessions(engine)
    me = queue.worker_id()
    n = 0
    last_reap = 0.0
    claims: list[queue.Claim] = []
    try:
        while True:
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            if time.monotonic() - last_reap > queue.LEASE_SECONDS / 2:
                with_retry(lambda: _in_session(session_factory, queue.reap), "reaping expired leases")
                last_reap = time.monotonic()
            # Ctrl-C between a claim's commit and this assignment would strand the runs as "running" until
            # their lease expired: the claim is one uninterruptible step.
            with interrupts_deferred():
                claims = with_retry(lambda: _in_session(session_factory, queue.claim_pack, me, study_ids, pack),
                                    "claiming runs")
            if claims:
                log.info("%s claimed runs %s (attempts %s)", me, [c.run_id for c in claims],
                         [c.attempt for c in claims])
            if not claims:
                # Before calling the queue empty, return runs of dead workers to it (they may be ours to finish).
                if with_retry(lambda: _in_session(session_factory, queue.reap), "reaping expired leases"):
                    last_reap = time.monotonic()
                    continue
                # A tuning study queues its next trials as earlier ones end: tell them, ask, and wait for the
                # trials others are training before calling it done.
                if with_retry(lambda: _advance(session_factory, study_ids), "advancing the tuners"):
                    continue
                if with_retry(lambda: _in_session(session_factory, queue.pending_count, study_ids),
                              "counting pending runs"):
                    continue  # another worker's advance queued runs meanwhile
                if with_retry(lambda: _in_session(session_factory, _tuning_in_progress, study_ids),
                              "checking the tuners"):
                    if stop is not None:
                        stop.wait(min(poll_s, 1.0))
                    else:
                        time.sleep(min(poll_s, 1.0))
                    continue
                if not forever:
                    return n
                if stop is not None:
                    stop.wait(poll_s)
                else:
                    time.sleep(poll_s)
                continue
            train_claimed(session_factory, claims, me, device, checkpoints, stop)
            n += len(claims)
            claims = []
            with_retry(lambda: _advance(session_factory, study_ids), "advancing the tuners")
    except KeyboardInterrupt:
        if claims:  # runs already finished stay finished: release only touches runs still running as ours
            log.info("%s interrupted: giving runs %s back to the queue", me, [c.run_id for c in claims])
            with interrupts_deferred():
                for c in claims:
                    with_retry(lambda c=c: _release(session_factory, c, me), f"releasing run {c.run_id}")
        raise


def _advance(session_factory, study_ids: list[int] | None) -> int:  # noqa: ANN001
    from wqe.study import tuning

    return tuning.advance(session_factory, study_ids)


def _tuning_in_progress(session, study_ids: list[int] | None) -> bool:  # noqa: ANN001
    from wqe.study import tuning

    return tuning.in_progress(session, study_ids)


def _release(session_factory, claim: queue.Claim, worker: str) -> None:
    _in_session(session_factory, queue.release, claim, worker)


def _in_session(session_factory, fn: Callable[..., T], *args: Any) -> T:
    """``fn(session, *args)`` in a fresh session: with_retry must never reuse a session whose transaction failed."""
    with session_factory() as s:
        return fn(s, *args)


def _worker_main(url: str, study_ids: list[int] | None, device: str, pack: int = 1,
                 checkpoints: CheckpointSettings | None = None) -> None:
    configure_from_env()  # a spawned process starts with no logging set up
    try:
        work(url, study_ids, device=device, pack=pack, checkpoints=checkpoints)
    except KeyboardInterrupt:
        sys.exit(INTERRUPTED)  # its runs went back to the queue; tell the pool it was stopped, not done


def run_pool(url: str, study_ids: list[int] | None, workers: int, device: str = "cpu",
             on_tick: Callable[[], None] | None = None, tick_s: float = 1.0, pack: int = 1,
             checkpoints: CheckpointSettings | None = None) -> None:
    """Start ``workers`` local worker processes on the studies and wait for the queue to drain.

    ``on_tick`` is called about every ``tick_s`` seconds (the live progress display). A worker that dies is
    reaped at once (its run goes back to the queue) and replaced while work remains. A worker stopped by
    Ctrl-C stops the pool (KeyboardInterrupt), even if this process did not see the signal itself: on a busy
    machine the pool must never mistake its interrupted workers for a drained queue.
    """
    ctx = mp.get_context("spawn")
    engine = make_engine(url)
    session_factory = sessions(engine)

    def start() -> mp.Process:
        p = ctx.Process(target=_worker_main, args=(url, study_ids, device, pack, checkpoints), daemon=False)
        p.start()
        return p

    procs = [start() for _ in range(workers)]
    last_reap = time.monotonic()
    try:
        while procs:
            time.sleep(tick_s)
            if on_tick:
                on_tick()
            if time.monotonic() - last_reap > queue.LEASE_SECONDS / 2:
                with_retry(lambda: _in_session(session_factory, queue.reap), "reaping expired leases")
                last_reap = time.monotonic()
            alive, interrupted = [], False
            for p in procs:
                if p.is_alive():
                    alive.append(p)
                elif p.exitcode == INTERRUPTED:
                    interrupted = True
                elif p.exitcode not in (0, None):
                    log.warning("worker process %d died (exit code %s); reaping its runs", p.pid, p.exitcode)
                    with_retry(lambda: _in_session(session_factory, queue.reap), "reaping a dead worker's runs")
                    pending = with_retry(lambda: _in_session(session_factory, queue.pending_count, study_ids),
                                         "counting pending runs") or \
                        with_retry(lambda: _in_session(session_factory, _tuning_in_progress, study_ids),
                                   "checking the tuners")
                    if pending:
                        alive.append(start())
            procs = alive
            if interrupted:
                log.info("a worker was interrupted: stopping the pool")
                raise KeyboardInterrupt
    except KeyboardInterrupt:
        # The workers saw the same Ctrl-C: each saves its runs' checkpoints and gives them back (a pack of big
        # replay buffers takes seconds); a second SIGINT would cut that short, so it waits for them first.
        deadline = time.monotonic() + 30
        for p in procs:
            p.join(timeout=max(0.0, deadline - time.monotonic()))
        for p in procs:  # one that did not (it was not in the terminal's process group): ask it to
            if p.is_alive():
                os.kill(p.pid, signal.SIGINT)
        for p in procs:
            p.join(timeout=30)
        raise
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        if on_tick:
            on_tick()
