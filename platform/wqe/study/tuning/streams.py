"""Tuner streams: starting a tuning study's streams, and advancing each (tell, adopt, ask, retrain and finish).

:func:`advance` is called by every worker between packs (no driver process is needed). It takes each stream
that needs advancing under its lease (:mod:`wqe.study.tuning.lease`) and advances it in four phases, each a
function below: tell Optuna every trial whose run ended; adopt the trials a dead worker asked but never
queued; ask the next batch (or the rest of a batch whose asking was cut off); and once every trial is told,
retrain the best on fresh seeds and finish the stream. Optuna itself is reached only through
:mod:`wqe.study.tuning.adapter`.

No transaction of ours stays open while Optuna writes on its own connection: an SQLite reader whose snapshot
is older than another connection's write could not write afterwards. Each write of ours is a short
transaction of its own.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from sqlalchemy import func, select
from sqlalchemy.orm import Session

import wqe.study.tuning.adapter as adapter
import wqe.study.tuning.lease as lease
from wqe.rl.config import MemberConfig
from wqe.store.engine import sessions
from wqe.store.models import Run, Study, Tuner, TuningRun
from wqe.study import seeds
from wqe.study.errors import LeaseLost, TuningError
from wqe.study.rows import ensemble_row, run_row
from wqe.study.sampling import search_space
from wqe.study.spec import StudySpec, run_config, validate_spec
from wqe.vocab import BEST_PREFIX, RETRAIN, SINGLE, TRIAL, TRIAL_PREFIX, RunStatus

log = logging.getLogger(__name__)


def stream_name(study: str, tuner: str, seed: int) -> str:
    """The Optuna study of one stream (wqe study names have no '/')."""
    return f"{study}/{tuner}/seed-{seed}"


def space_of(spec: StudySpec) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """The tuned space: (constants, name -> allowed values of the varying hyperparameters)."""
    full = search_space(spec.members.space)
    return ({k: v[0] for k, v in full.items() if len(v) == 1}, {k: list(v) for k, v in full.items() if len(v) > 1})


def check_free(session: Session, name: str, spec: StudySpec) -> None:
    """TuningError if the database already holds an Optuna study a new tuning study ``name`` would create."""
    taken = adapter.study_names(adapter.storage_url(session))
    clash = sorted(taken & {stream_name(name, t, k) for t in spec.tuning.tuners for k in range(spec.tuning.seeds)})
    if clash:
        raise TuningError(f"the database already holds the Optuna study {clash[0]!r}: create the wqe study "
                          "under another name (--name)")


def start(session: Session, study: Study, spec: StudySpec) -> None:
    """Create a new tuning study's streams (one Optuna study each) and ask their first batches."""
    url = adapter.storage_url(session)
    for tuner in spec.tuning.tuners:
        for k in range(spec.tuning.seeds):
            name = stream_name(study.name, tuner, k)
            adapter.create_stream(url, name, adapter.make_pruner(tuner, spec))
            session.add(Tuner(study_id=study.id, tuner=tuner, seed=k, optuna_study=name, finished=False))
    session.commit()
    advance(sessions(session.get_bind()), [study.id])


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
        TuningRun.tuner_id == tuner_id, TuningRun.role == TRIAL, TuningRun.state == "running")).scalars().all()
    return not rows or any(st in (RunStatus.done, RunStatus.failed, RunStatus.pruned) for st in rows)


#: (stream, first line of the error) already logged: a stream that keeps failing to advance warns once.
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
            if not needed or not lease.lock(s, tuner_id):
                continue
            try:
                if study_id not in specs:
                    specs[study_id] = validate_spec(s.get(Study, study_id).spec, "stored tuning spec", imports=False)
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
                lease.unlock(s, tuner_id)
    return created


@dataclass
class _Stream:
    """One stream as an advance sees it: its row, its Optuna study and its trials so far."""

    tuner: Tuner
    #: The stream's index among its study's streams (its block of seeds).
    ix: int
    study: Any  # the Optuna study (opened by the adapter)
    #: wqe's trial runs by trial number: (record, run); None for a trial queued by this advance.
    trials: dict[int, tuple[TuningRun, Run] | None]

    def running(self) -> set[int]:
        """The trials in flight: queued, not told."""
        return {n for n, v in self.trials.items() if v is None or v[0].state == "running"}


def _advance_stream(s: Session, tuner_id: int, spec: StudySpec) -> int:
    """Advance one stream whose lease this process holds (the four phases); returns how many runs it queued."""
    st = _load_stream(s, tuner_id, spec)
    s.commit()  # no transaction of ours stays open while Optuna writes (see the module's docstring)
    _tell_ended(s, st)
    created = _adopt_orphans(s, st, spec)
    asked = adapter.asked_count(st.study)
    if _batch_due(st, spec, asked):
        return created + _ask_batch(s, st, spec, asked)
    if not st.running() and asked >= spec.tuning.trials:  # every trial of the budget asked and told
        created += _retrain_best_and_finish(s, st, spec)
    return created


def _load_stream(s: Session, tuner_id: int, spec: StudySpec) -> _Stream:
    """Read stream ``tuner_id``: its row, its index in the study, its Optuna study and wqe's trial runs."""
    t = s.get(Tuner, tuner_id)
    streams = [(x.tuner, x.seed) for x in s.scalars(select(Tuner).where(Tuner.study_id == t.study_id)
                                                    .order_by(Tuner.id))]
    ostudy = adapter.load_stream(adapter.storage_url(s), t.optuna_study, adapter.make_pruner(t.tuner, spec))
    rows = s.execute(select(TuningRun, Run).join(Run, Run.id == TuningRun.run_id).where(
        TuningRun.tuner_id == t.id, TuningRun.role == TRIAL)).all()
    return _Stream(t, streams.index((t.tuner, t.seed)), ostudy, {tr.number: (tr, run) for tr, run in rows})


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


def _tell_ended(s: Session, st: _Stream) -> None:
    """Phase 1: tell every trial whose run ended (Optuna first: a crash between the two is caught by the
    adapter's skip of a trial Optuna already holds finished)."""
    t = st.tuner
    for tr, run in [v for v in st.trials.values() if v is not None]:
        if tr.state != "running":
            continue
        told = _tell_state(run)
        if told is None:
            continue
        state, value = told
        lease.renew(s, t.id)
        adapter.tell(st.study, tr.number, state, value)
        tr.state, tr.value = state, value
        tr.steps = run.steps_total if run.status == RunStatus.done else int(run.progress_step or 0)
        s.commit()
        log.info("%s: trial %d told %s%s", t.optuna_study, tr.number, state,
                 f" ({value:.4g})" if value is not None else "")


def _adopt_orphans(s: Session, st: _Stream, spec: StudySpec) -> int:
    """Phase 2: queue a trial asked by a worker that died before queueing its run (or, if the ask was cut off
    before all its parameters were written, tell it FAIL: it never was a whole configuration)."""
    constants, varying = space_of(spec)
    created = 0
    for asked in adapter.running_trials(st.study):
        if asked.number in st.trials:
            continue
        lease.renew(s, st.tuner.id)
        if set(asked.params) != set(varying):
            adapter.tell(st.study, asked.number, "failed")
            log.warning("%s: trial %d was asked only in part (a worker died); told failed", st.tuner.optuna_study,
                        asked.number)
            continue
        _queue_trial(s, st, spec, asked, {**constants, **asked.params})
        created += 1
    return created


def _batch_due(st: _Stream, spec: StudySpec, asked: int) -> bool:
    """Whether to ask, with ``asked`` trials asked so far: the next batch once the last one is all told; or the
    rest of a batch whose asking was cut off (every trial before it told), so a batch is always asked from
    the same history."""
    p, running = spec.tuning.parallel, st.running()
    batch_start = (asked // p) * p
    top_up = asked % p != 0 and not any(n < batch_start for n in running)
    return asked < spec.tuning.trials and (not running or top_up)


def _ask_batch(s: Session, st: _Stream, spec: StudySpec, asked: int) -> int:
    """Phase 3: ask the trials that complete the current batch (within the budget), ``asked`` trials asked so
    far, and queue each; returns how many."""
    constants, varying = space_of(spec)
    p = spec.tuning.parallel
    n = min(p - asked % p, spec.tuning.trials - asked)
    for _ in range(n):
        lease.renew(s, st.tuner.id)
        sampler = adapter.make_sampler(st.tuner.tuner, seeds.ask_seed(spec.seed, st.ix, asked), spec)
        trial = adapter.ask(st.study, sampler, varying)
        _queue_trial(s, st, spec, trial, {**constants, **trial.params})
        asked += 1
    return n


def _retrain_best_and_finish(s: Session, st: _Stream, spec: StudySpec) -> int:
    """Phase 4: queue the best trial's retrains on fresh seeds, and the stream is done (one commit: never
    twice); returns how many runs it queued."""
    t = st.tuner
    lease.renew(s, t.id)
    done = adapter.completed_trials(st.study)
    have = s.scalar(select(func.count()).select_from(TuningRun).where(TuningRun.tuner_id == t.id,
                                                                      TuningRun.role == RETRAIN))
    created = 0
    if done:
        number, value = max(done, key=lambda nv: (nv[1], -nv[0]))  # the first of equals, as Optuna's best_trial
        best_tr, best_run = st.trials[number]
        if not have:
            created = _queue_retrains(s, st, spec, number, best_tr.params, best_run.ensemble_id)
        t.note = f"best trial {number}: {value:.6g}"
    else:
        t.note = "no trial completed: no best configuration to retrain"
        log.warning("%s: %s", t.optuna_study, t.note)
    t.finished = True
    s.commit()
    return created


def _queue_trial(s: Session, st: _Stream, spec: StudySpec, trial: adapter.AskedTrial,
                 params: dict[str, Any]) -> None:
    """Queue ``trial`` with ``params`` (its own and the space's constants) as a run of a one-member ensemble,
    in a commit of its own."""
    t, env = st.tuner, spec.envs[0]
    member = MemberConfig(**params)
    member = member.model_copy(update={"label": f"{t.tuner} seed {t.seed} trial {trial.number}: {member.short()}"})
    ens = ensemble_row(t.study_id, env, TRIAL_PREFIX + t.tuner, [member.model_dump(mode="json")])
    s.add(ens)
    s.flush()
    seed = seeds.trial_seed(spec.seed, st.ix, trial.number)
    run = run_row(t.study_id, ens.id, env, ens.group_name, SINGLE, "online", seed, trial.number,
                  run_config(spec, env, SINGLE, "online", seed))
    s.add(run)
    s.flush()
    s.add(TuningRun(run_id=run.id, tuner_id=t.id, role=TRIAL, number=trial.number, optuna_trial_id=trial.trial_id,
                    state="running", params=dict(params)))
    s.commit()  # one trial at a time: a crash leaves at most one asked trial unqueued, which is adopted
    st.trials[trial.number] = None  # queued by this advance: in flight


def _queue_retrains(s: Session, st: _Stream, spec: StudySpec, number: int, params: dict[str, Any],
                    ensemble_id: int) -> int:
    """Queue the retrains of trial ``number`` (its ensemble, fresh seeds); flushed, committed by the caller."""
    t, env = st.tuner, spec.envs[0]
    for r in range(spec.tuning.retrain):
        seed = seeds.retrain_seed(spec.seed, st.ix, r)
        run = run_row(t.study_id, ensemble_id, env, BEST_PREFIX + t.tuner, SINGLE, "online", seed, r,
                      run_config(spec, env, SINGLE, "online", seed))
        s.add(run)
        s.flush()
        s.add(TuningRun(run_id=run.id, tuner_id=t.id, role=RETRAIN, number=number, state=RETRAIN,
                        params=dict(params)))
    s.flush()  # committed with the stream's end by the caller: retrains are queued once
    return spec.tuning.retrain
