"""Tuning studies: tuning one member over a space with Optuna, against ensembles drawn from that space.

The paper's claim is that an online weighted ensemble decreases the hyperparameter tuning effort; a study of
``kind = "tuning"`` measures it. Its ``[tuning]`` table names tuners (a sampler, TPE or random search,
optionally with a pruner on the intermediate test returns: Hyperband or successive halving), each run with
``seeds`` independent seeds (*streams*). Each stream is one Optuna study in Optuna's own RDB storage on the
study's database URL (``optuna-dashboard URL`` opens them), named ``STUDY/TUNER/seed-K``.

How a stream goes (:func:`advance`, called by every worker between packs, so no driver process is needed):

- It asks a batch of ``parallel`` trials through Optuna's ask-and-tell API (TPE's constant liar treats the
  batch's pending trials as bad, so a batch spreads out) and queues each trial as a run of a one-member
  ensemble. Workers train trial runs like any other, in packs with other runs.
- A trial whose run ended is told: done with a finite performance: COMPLETE with it (the mean of its last
  ``metric_window`` tests, as for every run); failed (its member diverged, its task raised or returned a
  NaN, a worker kept dying: the queue's ``max_attempts``) or a non-finite performance: FAIL; stopped by the
  pruner: PRUNED. The tuner goes on either way. A run whose worker died is retried by the queue first (it resumes
  from its checkpoint) and told once, when it has ended.
- When every trial of a batch is told, the next batch is asked: a stream is a sequence of batches, so its
  trials are the same whatever the workers' timing (a pruner's decision with ``parallel > 1`` can depend on
  which trial of a batch reaches a rung first, as in Optuna itself).
- When all ``trials`` are told, the best COMPLETE trial is retrained on ``retrain`` fresh seeds (seeds no
  trial and no ensemble run used), so selection bias does not flatter tuning.

Never asked or told twice: a stream is advanced only by whoever holds its lease (a conditional UPDATE of
``wqe_tuners``, like a run's claim), a tell skips a trial Optuna already has finished, and a trial asked by
a worker that died before queueing its run is adopted (queued) by the next advance.

Inside the worker (:class:`TrialWatch`), after each test point: a trial whose member diverged (a non-finite
TD error once training has begun) stops there and is recorded as failed, so it is told FAIL; a trial with a
pruner reports its running performance (the mean of its last ``metric_window`` tests so far) at that
environment step and asks ``should_prune``; a pruned run stops there (its pack-mates go on), is stored as
``pruned`` with the steps it spent, and is told PRUNED.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import uuid
import warnings
from datetime import timedelta
from typing import Any, Callable, NamedTuple, Sequence

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from wqe.measure import performance
from wqe.study.errors import LeaseLost, TuningError
from wqe.store.engine import sessions
from wqe.store.models import Ensemble, Member, Run, Study, TestPoint, Tuner, TuningRun, utcnow
from wqe.study import seeds
from wqe.study.spec import StudySpec, run_config, validate_spec
from wqe.vocab import BEST_PREFIX, SINGLE, TRIAL_PREFIX, RunStatus

#: Seconds a stream's lease lasts: one advance takes well under a second; a holder that died lets go after it.
STREAM_LEASE_S = 60.0
log = logging.getLogger(__name__)


def _optuna():  # noqa: ANN202
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    return optuna


_STORAGES: dict[str, Any] = {}


def storage_url(session: Session) -> str:
    """The study database's URL (Optuna's storage lives on the same one)."""
    return session.get_bind().url.render_as_string(hide_password=False)


def optuna_storage(url: str):  # noqa: ANN201
    """Optuna's RDB storage on ``url`` (one per process and URL)."""
    if url not in _STORAGES:
        optuna = _optuna()
        kwargs: dict[str, Any] = {"pool_pre_ping": True}
        if url.startswith("sqlite"):
            kwargs = {"connect_args": {"timeout": 30}}  # workers write the same file: wait for the lock
        _STORAGES[url] = optuna.storages.RDBStorage(url, engine_kwargs=kwargs)
    return _STORAGES[url]


def stream_name(study: str, tuner: str, seed: int) -> str:
    """The Optuna study of one stream (wqe study names have no '/')."""
    return f"{study}/{tuner}/seed-{seed}"


def split_tuner(tuner: str) -> tuple[str, str | None]:
    """``tpe+hyperband`` -> (``tpe``, ``hyperband``)."""
    sampler, _, pruner = tuner.partition("+")
    return sampler, pruner or None


def space_of(spec: StudySpec) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """The tuned space: (constants, name -> allowed values of the varying hyperparameters)."""
    from wqe.study.sampling import search_space

    full = search_space(spec.members.space)
    return ({k: v[0] for k, v in full.items() if len(v) == 1}, {k: list(v) for k, v in full.items() if len(v) > 1})


def _sampler(tuner: str, seed: int, spec: StudySpec):  # noqa: ANN202
    optuna = _optuna()
    kind, _ = split_tuner(tuner)
    if kind == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=spec.tuning.startup(), constant_liar=True)


def make_pruner(tuner: str, spec: StudySpec):  # noqa: ANN201
    """The Optuna pruner of ``tuner`` (NopPruner without one), in environment steps."""
    optuna = _optuna()
    _, kind = split_tuner(tuner)
    steps = spec.steps_for(spec.envs[0])
    t = spec.tuning
    low = t.min_resource or max(1, steps // 9)
    if kind == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=low, max_resource=steps, reduction_factor=t.reduction_factor)
    if kind == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=low, reduction_factor=t.reduction_factor)
    return optuna.pruners.NopPruner()


def check_free(session: Session, name: str, spec: StudySpec) -> None:
    """TuningError if the database already holds an Optuna study a new tuning study ``name`` would create."""
    optuna = _optuna()
    taken = {s.study_name for s in optuna.get_all_study_summaries(optuna_storage(storage_url(session)))}
    clash = sorted(taken & {stream_name(name, t, k) for t in spec.tuning.tuners for k in range(spec.tuning.seeds)})
    if clash:
        raise TuningError(f"the database already holds the Optuna study {clash[0]!r}: create the wqe study "
                          "under another name (--name)")


def start(session: Session, study: Study, spec: StudySpec) -> None:
    """Create a new tuning study's streams (one Optuna study each) and ask their first batches."""
    optuna = _optuna()
    store = optuna_storage(storage_url(session))
    for tuner in spec.tuning.tuners:
        for k in range(spec.tuning.seeds):
            name = stream_name(study.name, tuner, k)
            try:
                optuna.create_study(storage=store, study_name=name, direction="maximize",
                                    pruner=make_pruner(tuner, spec))
            except optuna.exceptions.DuplicatedStudyError:
                raise TuningError(f"the database already holds an Optuna study {name!r}: create the wqe study "
                                  "under another name (--name)") from None
            session.add(Tuner(study_id=study.id, tuner=tuner, seed=k, optuna_study=name, finished=False))
    session.commit()
    advance(sessions(session.get_bind()), [study.id])


#: Who holds a stream's lease: this process, made unique (two containers can share a hostname and a pid).
_OWNER = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def _lock(s: Session, tuner_id: int) -> bool:
    now = utcnow()
    res = s.execute(update(Tuner).where(
        Tuner.id == tuner_id, Tuner.finished.is_(False),
        (Tuner.lock_owner.is_(None)) | (Tuner.lock_until < now)).values(
        lock_owner=_OWNER, lock_until=now + timedelta(seconds=STREAM_LEASE_S)))
    s.commit()
    return res.rowcount == 1


def _renew(s: Session, tuner_id: int) -> None:
    """Extend the lease before each write; LeaseLost if it ran out meanwhile (another may hold it now)."""
    now = utcnow()
    res = s.execute(update(Tuner).where(Tuner.id == tuner_id, Tuner.lock_owner == _OWNER, Tuner.lock_until > now)
                    .values(lock_until=now + timedelta(seconds=STREAM_LEASE_S)))
    s.commit()
    if res.rowcount != 1:
        raise LeaseLost(f"tuner stream {tuner_id}: lease lost mid-advance")


def _unlock(s: Session, tuner_id: int) -> None:
    s.execute(update(Tuner).where(Tuner.id == tuner_id, Tuner.lock_owner == _OWNER).values(lock_owner=None,
                                                                                             lock_until=None))
    s.commit()


def _open(study_ids: Sequence[int] | None, *columns: Any):  # noqa: ANN202
    """The streams (of ``study_ids``, or of every study) that are not finished."""
    q = select(*columns).where(Tuner.finished.is_(False))
    return q if study_ids is None else q.where(Tuner.study_id.in_(list(study_ids)))


def in_progress(session: Session, study_ids: Sequence[int] | None = None) -> bool:
    """Whether some tuning stream (of ``study_ids``, or of any study) may still queue runs."""
    return session.scalar(_open(study_ids, Tuner.id).limit(1)) is not None


def open_streams(session: Session, study_ids: Sequence[int] | None = None) -> int:
    """How many tuning streams (of ``study_ids``, or of any study) are not finished."""
    return int(session.scalar(_open(study_ids, func.count(Tuner.id))))


def _needs_advance(s: Session, tuner_id: int) -> bool:
    """A cheap read first (idle workers ask every second): a stream needs advancing when a trial's run has
    ended untold, or when no trial is in flight (a batch to ask, a budget to close, an orphan to adopt)."""
    rows = s.execute(select(Run.status).join(TuningRun, TuningRun.run_id == Run.id).where(
        TuningRun.tuner_id == tuner_id, TuningRun.role == "trial", TuningRun.state == "running")).scalars().all()
    return not rows or any(st in (RunStatus.done, RunStatus.failed, RunStatus.pruned) for st in rows)


_REPORTED: set[tuple[int, str]] = set()


def advance(session_factory: Callable[[], Session], study_ids: Sequence[int] | None) -> int:
    """Tell every ended trial, ask new batches and queue retrains, for each stream nobody else is advancing;
    returns how many runs it queued. A stream that cannot be advanced (its Optuna study gone, the database
    away) is logged and left for the next call; the other streams go on."""
    with session_factory() as s:
        streams = s.execute(_open(study_ids, Tuner.id, Tuner.study_id).order_by(Tuner.id)).all()
    if not streams:
        return 0
    specs: dict[int, StudySpec] = {}
    created = 0
    for tuner_id, study_id in streams:
        with session_factory() as s:
            needed = _needs_advance(s, tuner_id)
            s.rollback()
            if not needed or not _lock(s, tuner_id):
                continue
            try:
                if study_id not in specs:
                    specs[study_id] = validate_spec(s.get(Study, study_id).spec, "stored tuning spec")
                created += _advance_stream(s, tuner_id, specs[study_id])
            except LeaseLost as err:
                log.warning("%s; its new holder goes on", err)
            except Exception as err:  # noqa: BLE001 - one stream's trouble must not stop the others (or the worker)
                line = str(err).splitlines()[0] if str(err) else type(err).__name__
                if (tuner_id, line) not in _REPORTED:
                    _REPORTED.add((tuner_id, line))
                    log.warning("tuner stream %d not advanced now (%s: %s); trying again later", tuner_id,
                                type(err).__name__, line)
            finally:
                s.rollback()
                _unlock(s, tuner_id)
    return created


def _tell_state(run: Run) -> tuple[str, float | None] | None:
    """What an ended trial run tells: (state, value); None while it has not ended."""
    if run.status == RunStatus.done:
        ok = run.performance is not None and math.isfinite(run.performance)
        return ("complete", run.performance) if ok else ("failed", None)
    if run.status == RunStatus.failed:
        return ("failed", None)
    if run.status == RunStatus.pruned:
        return ("pruned", None)
    return None


def _advance_stream(s: Session, tuner_id: int, spec: StudySpec) -> int:
    optuna = _optuna()
    from optuna.distributions import CategoricalDistribution
    from optuna.trial import TrialState

    t = s.get(Tuner, tuner_id)
    study = s.get(Study, t.study_id)
    streams = [(x.tuner, x.seed) for x in s.scalars(select(Tuner).where(Tuner.study_id == study.id).order_by(Tuner.id))]
    stream_ix = streams.index((t.tuner, t.seed))
    ostudy = optuna.load_study(study_name=t.optuna_study, storage=optuna_storage(storage_url(s)),
                               pruner=make_pruner(t.tuner, spec))
    states = {"complete": TrialState.COMPLETE, "failed": TrialState.FAIL, "pruned": TrialState.PRUNED}
    rows = s.execute(select(TuningRun, Run).join(Run, Run.id == TuningRun.run_id).where(
        TuningRun.tuner_id == t.id, TuningRun.role == "trial")).all()
    by_number = {tr.number: (tr, run) for tr, run in rows}
    # No transaction of ours stays open while Optuna writes on its own connection: an SQLite reader whose
    # snapshot is older than another connection's write could not write afterwards. Each write of ours below
    # is a short transaction of its own.
    s.commit()
    # 1. Tell every trial whose run ended (Optuna first: a crash between the two is caught by skip_if_finished).
    for tr, run in rows:
        if tr.state != "running":
            continue
        told = _tell_state(run)
        if told is None:
            continue
        state, value = told
        _renew(s, t.id)
        ostudy.tell(tr.number, value if state == "complete" else None, state=states[state], skip_if_finished=True)
        tr.state, tr.value = state, value
        tr.steps = run.steps_total if run.status == RunStatus.done else int(run.progress_step or 0)
        s.commit()
        log.info("%s: trial %d told %s%s", t.optuna_study, tr.number, state,
                 f" ({value:.4g})" if value is not None else "")
    constants, varying = space_of(spec)
    dists = {k: CategoricalDistribution(v) for k, v in varying.items()}
    created = 0
    # 2. A trial asked by a worker that died before queueing its run: queue it now (or, if the ask was cut off
    #    before all its parameters were written, tell it FAIL: it never was a whole configuration).
    for ft in ostudy.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if ft.number not in by_number:
            _renew(s, t.id)
            if set(ft.params) != set(varying):
                ostudy.tell(ft.number, state=TrialState.FAIL, skip_if_finished=True)
                log.warning("%s: trial %d was asked only in part (a worker died); told failed", t.optuna_study,
                            ft.number)
                continue
            _queue_trial(s, t, spec, stream_ix, ft.number, ft._trial_id, {**constants, **ft.params})
            by_number[ft.number] = None  # queued
            created += 1
    running = {tr.number for tr, _ in rows if tr.state == "running"} | \
        {n for n, v in by_number.items() if v is None}
    asked = len(ostudy.get_trials(deepcopy=False))
    # 3. The next batch once the last one is all told; or the rest of a batch whose asking was cut off (every
    #    trial before it told), so a batch is always asked from the same history.
    p, budget = spec.tuning.parallel, spec.tuning.trials
    batch_start = (asked // p) * p
    top_up = asked % p != 0 and not any(n < batch_start for n in running)
    if asked < budget and (not running or top_up):
        for _ in range(min(p - asked % p, budget - asked)):
            _renew(s, t.id)
            ostudy.sampler = _sampler(t.tuner, seeds.ask_seed(spec.seed, stream_ix, asked), spec)
            trial = ostudy.ask(dists)
            _queue_trial(s, t, spec, stream_ix, trial.number, trial._trial_id, {**constants, **trial.params})
            asked += 1
            created += 1
        return created
    # 4. Every trial told: retrain the best on fresh seeds, and the stream is done (one commit: never twice).
    if not running and asked >= budget:
        _renew(s, t.id)
        done = ostudy.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        have = s.scalar(select(func.count()).select_from(TuningRun).where(TuningRun.tuner_id == t.id,
                                                                          TuningRun.role == "retrain"))
        if done:
            best = max(done, key=lambda ft: (ft.value, -ft.number))  # the first of equals, as Optuna's best_trial
            best_tr, best_run = by_number[best.number]
            if not have:
                created += _queue_retrains(s, t, spec, stream_ix, best.number, best_tr.params, best_run.ensemble_id)
            t.note = f"best trial {best.number}: {best.value:.6g}"
        else:
            t.note = "no trial completed: no best configuration to retrain"
            log.warning("%s: %s", t.optuna_study, t.note)
        t.finished = True
        s.commit()
    return created


def _queue_trial(s: Session, t: Tuner, spec: StudySpec, stream_ix: int, number: int, trial_id: int,
                 params: dict[str, Any]) -> None:
    from wqe.rl.config import MemberConfig

    env = spec.envs[0]
    member = MemberConfig(**params)
    member = member.model_copy(update={"label": f"{t.tuner} seed {t.seed} trial {number}: {member.short()}"})
    ens = Ensemble(study_id=t.study_id, env=env, group_name=TRIAL_PREFIX + t.tuner,
                   members=[Member(position=0, config=member.model_dump(mode="json"))])
    s.add(ens)
    s.flush()
    seed = seeds.trial_seed(spec.seed, stream_ix, number)
    cfg = run_config(spec, env, SINGLE, "online", seed)
    run = Run(study_id=t.study_id, ensemble_id=ens.id, env=env, group_name=ens.group_name, aggregation=SINGLE,
              mode="online", seed=seed, replicate=number, config=cfg, steps_total=cfg["steps"])
    s.add(run)
    s.flush()
    stored = {k: v for k, v in params.items()}
    s.add(TuningRun(run_id=run.id, tuner_id=t.id, role="trial", number=number, optuna_trial_id=trial_id,
                    state="running", params=stored))
    s.commit()  # one trial at a time: a crash leaves at most one asked trial unqueued, which is adopted


def _queue_retrains(s: Session, t: Tuner, spec: StudySpec, stream_ix: int, number: int, params: dict[str, Any],
                    ensemble_id: int) -> int:
    env = spec.envs[0]
    for r in range(spec.tuning.retrain):
        seed = seeds.retrain_seed(spec.seed, stream_ix, r)
        cfg = run_config(spec, env, SINGLE, "online", seed)
        run = Run(study_id=t.study_id, ensemble_id=ensemble_id, env=env, group_name=BEST_PREFIX + t.tuner,
                  aggregation=SINGLE, mode="online", seed=seed, replicate=r, config=cfg, steps_total=cfg["steps"])
        s.add(run)
        s.flush()
        s.add(TuningRun(run_id=run.id, tuner_id=t.id, role="retrain", number=number, state="retrain",
                        params=dict(params)))
    s.flush()  # committed with the stream's end by the caller: retrains are queued once
    return spec.tuning.retrain


class TrialWatch:
    """A trial run's watch inside its worker, called after each of its test points.

    Divergence: a non-finite mean |TD error| once training has begun (after the member's observation steps)
    stops the run as failed (``stop_error``): its member diverged, and the trial is told FAIL. Pruning (a
    tuner with a pruner): the running performance (the mean of the last ``metric_window`` tests so far) is
    reported to Optuna at that environment step, and ``should_prune`` may stop the run (``stop_run``). The
    database being away does not stop training: a report that fails is logged and skipped."""

    def __init__(self, url: str, optuna_study: str, trial_id: int | None, number: int, pruner: Any, window: int,
                 observation_steps: int, earlier: Sequence[tuple[int, float]] = ()) -> None:
        self.url, self.optuna_study, self.trial_id, self.pruner, self.window = url, optuna_study, trial_id, pruner, window
        self.number = number
        self.observation_steps = observation_steps
        self.points = [_Point(step, ret) for step, ret in earlier]
        self.stop_run = False
        self.stop_error: str | None = None
        self._trial = None

    def _get(self):  # noqa: ANN202
        if self._trial is None:
            optuna = _optuna()
            study = optuna.load_study(study_name=self.optuna_study, storage=optuna_storage(self.url), pruner=self.pruner)
            self._trial = optuna.trial.Trial(study, self.trial_id)
        return self._trial

    def on_test(self, point: Any) -> None:
        """Check the trial for divergence, report its performance so far (after step 0) and decide whether it
        stops here."""
        self.points.append(_Point(point.step, point.ret))
        if point.step > self.observation_steps and not all(
                isinstance(x, (int, float)) and math.isfinite(x) for x in point.mean_abs_td):
            self.stop_run = True
            self.stop_error = (f"the member diverged: a non-finite TD error at step {point.step} (trial "
                               f"{self.number} of {self.optuna_study} is told failed)")
            log.warning("%s", self.stop_error)
            return
        if point.step == 0 or self.pruner is None:
            return
        value = performance(self.points, self.window)
        if not math.isfinite(value):
            return
        try:
            trial = self._get()
            trial.report(value, point.step)
            self.stop_run = bool(trial.should_prune())
        except Exception as err:  # noqa: BLE001 - pruning is an optimisation: never a reason to lose the run
            log.warning("trial %d of %s: pruning skipped at step %d: %s", self.number, self.optuna_study,
                        point.step, str(err).splitlines()[0] if str(err) else type(err).__name__)
            self._trial = None
            return
        if self.stop_run:
            log.info("trial %d of %s pruned at step %d (running performance %.4g)", self.number,
                     self.optuna_study, point.step, value)


class _Point(NamedTuple):
    step: int
    ret: float


def watches_for(session: Session, run_ids: Sequence[int], earlier: dict[int, Sequence[tuple[int, float]]]
                ) -> dict[int, TrialWatch]:
    """A :class:`TrialWatch` for each of ``run_ids`` that is a tuning trial (with its tuner's pruner, if any)."""
    rows = session.execute(select(TuningRun.run_id, TuningRun.optuna_trial_id, TuningRun.number, TuningRun.params,
                                  Tuner.tuner,
                                  Tuner.optuna_study, Tuner.study_id).join(Tuner, Tuner.id == TuningRun.tuner_id).where(
        TuningRun.run_id.in_(list(run_ids)), TuningRun.role == "trial")).all()
    out: dict[int, TrialWatch] = {}
    specs: dict[int, StudySpec] = {}
    for run_id, trial_id, number, params, tuner, name, study_id in rows:
        if study_id not in specs:
            specs[study_id] = validate_spec(session.get(Study, study_id).spec, "stored tuning spec")
        spec = specs[study_id]
        pruner = make_pruner(tuner, spec) if split_tuner(tuner)[1] is not None and trial_id is not None else None
        out[run_id] = TrialWatch(storage_url(session), name, trial_id, number, pruner, spec.metric_window,
                                 int(params.get("observation_steps", 1000)), earlier.get(run_id, ()))
    return out


def test_returns(session: Session, run_id: int) -> list[tuple[int, float]]:
    """A run's stored test points as (step, return) pairs, in order."""
    return [(tp.step, tp.ret) for tp in session.scalars(select(TestPoint).where(TestPoint.run_id == run_id)
                                                         .order_by(TestPoint.idx))]
