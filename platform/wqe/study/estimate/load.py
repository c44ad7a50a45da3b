"""What the estimate reads of a study (read only): its pending runs with their members, its tuner streams, the
pack size ``study run`` would use, and its tasks' sizes.

A tuning study's trials that no tuner has asked yet are unknown until the trials before them are told, so the
estimate stands in representative runs for them: trial ``n`` of stream ``k`` gets the parameters a random
sampler seeded with that trial's own ask seed draws from the tuned space (:func:`adapter.first_draw`). That
is exactly what random search asks, and what TPE asks in its random startup trials; TPE's later trials and
their cost depend on the results, and a random draw from the same space is the unbiased stand-in for a
space's cost. A stream's retrains (of its best trial, unknown too) stand in its first trial's member: one
representative draw. Trials queued already (each stream's first batch, from ``study create``) are their
stored selves. Runs running elsewhere are another worker's: they are not counted, and their trials count as
told.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.envs import EnvError, check_allowed, first_line, make_env, named_modules
from wqe.rl.config import ConfigError, MemberConfig, TrainConfig, describe_validation_error
from wqe.store.models import Ensemble, Member, Run, Tuner, TuningRun
from wqe.stored_spec import StoredSpec
from wqe.study import queue, remaining, seeds
from wqe.study.errors import QueueError
from wqe.study.estimate.model import QueuedRun, Stream
from wqe.vocab import SINGLE, TRIAL, RunStatus


class EstimateError(QueueError):
    """A study cannot be estimated (its members or tasks cannot be constructed here); one line."""


@dataclass
class StudyPlan:
    """A study's work left, as the estimate simulates it."""

    name: str
    runs: list[QueuedRun]  # pending, oldest first
    streams: list[Stream] = field(default_factory=list)  # a tuning study's unfinished streams
    pack: int = 1  # runs per pack, as ``study run`` would claim them
    running: int = 0  # runs another worker holds now (not counted)


def _members(session: Session, study_name: str, ensemble_ids: set[int]) -> dict[int, tuple[MemberConfig, ...]]:
    """Each ensemble's members, constructed; EstimateError naming the first that cannot be."""
    rows: dict[int, list[dict[str, Any]]] = {e: [] for e in ensemble_ids}
    for m in session.scalars(select(Member).where(Member.ensemble_id.in_(list(ensemble_ids)))
                             .order_by(Member.ensemble_id, Member.position)):
        rows[m.ensemble_id].append(m.config)
    out = {}
    for e, configs in sorted(rows.items()):
        try:
            out[e] = tuple(MemberConfig(**c) for c in configs)
        except (ValueError, TypeError) as err:
            group = session.scalar(select(Ensemble.group_name).where(Ensemble.id == e))
            why = describe_validation_error(err, "member") if hasattr(err, "errors") else str(err)
            raise EstimateError(f"study {study_name!r}: the members of ensemble {e} ({group}) cannot be constructed "
                                f"here: {why}") from None
        if not out[e]:
            raise EstimateError(f"study {study_name!r}: ensemble {e} has no members")
    return out


def check_run(study_name: str, run_id: int | None, config: dict[str, Any]) -> TrainConfig:
    """A run's config, constructed (its task allowed here, as a worker checks); EstimateError if it cannot be."""
    what = f"run {run_id}" if run_id is not None else "a trial to come"
    try:
        check_allowed(named_modules([config.get("env", "")], config.get("env_modules", ())))
        return TrainConfig(**config)
    except (EnvError, ConfigError) as err:
        raise EstimateError(f"study {study_name!r}: {what} cannot be constructed here: {first_line(err)}") from None
    except ValueError as err:  # pydantic's ValidationError
        why = describe_validation_error(err, "run config") if hasattr(err, "errors") else first_line(err)
        raise EstimateError(f"study {study_name!r}: {what} cannot be constructed here: {why}") from None


def task_dims(study_name: str, config: TrainConfig) -> tuple[int, int]:
    """The task's observation and action sizes (what a transition of its replay buffer holds)."""
    try:
        env = make_env(config.env, config.env_modules, **config.env_options)
    except EnvError as err:
        raise EstimateError(f"study {study_name!r}: {first_line(err)}") from None
    try:
        return (int(_size(env.observation_space.shape)), int(_size(env.action_space.shape)))
    finally:
        env.close()


def _size(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


def load_plan(session: Session, name: str, workers: int, pack: int) -> StudyPlan:
    """Read study ``name``'s work left (QueueError if there is no such study, EstimateError if its runs cannot
    be constructed here), with the pack size ``study run`` would claim with ``workers`` workers and ``pack``
    asked for (:func:`remaining.pack_size`). Reads only."""
    study = queue.get_study(session, name)
    rows = session.execute(select(Run.id, Run.ensemble_id, Run.config).where(
        Run.study_id == study.id, Run.status == RunStatus.pending).order_by(Run.id)).all()
    running = session.scalars(select(Run.id).where(Run.study_id == study.id, Run.status == RunStatus.running)).all()
    members = _members(session, name, {r.ensemble_id for r in rows})
    for r in rows:
        check_run(name, r.id, r.config)
    plan = StudyPlan(name, [QueuedRun(r.id, r.ensemble_id, r.config, members[r.ensemble_id]) for r in rows],
                     running=len(running))
    spec = StoredSpec.of(study)
    parallel = 0
    if spec.is_tuning and spec.tuning is not None:
        plan.streams = _streams(session, study, set(running))
        parallel = spec.tuning.parallel
    plan.pack = remaining.pack_size(pack, remaining.expected_runs(session, study.id, parallel), workers)
    return plan


def _streams(session: Session, study: Any, elsewhere: set[int]) -> list[Stream]:
    """A tuning study's unfinished streams, each with its trials asked and in flight, and its runs to come."""
    from wqe.study import tuning
    from wqe.study.spec import run_config, validate_spec

    spec = validate_spec(study.spec, "stored tuning spec", imports=False)
    constants, varying = tuning.space_of(spec)
    env = spec.envs[0]
    out = []
    for ix, t in enumerate(session.scalars(select(Tuner).where(Tuner.study_id == study.id).order_by(Tuner.id))):
        if t.finished:
            continue
        trials = session.execute(select(TuningRun.number, TuningRun.state, Run.id, Run.status, Run.ensemble_id).join(
            Run, Run.id == TuningRun.run_id).where(TuningRun.tuner_id == t.id, TuningRun.role == TRIAL)).all()
        in_flight = {r.id for r in trials if r.state == "running" and r.status == RunStatus.pending}
        first = min(trials, key=lambda r: r.number, default=None)
        representative = (first.ensemble_id, _members(session, study.name, {first.ensemble_id})[first.ensemble_id]
                          ) if first is not None else None
        out.append(Stream(spec.tuning.trials, spec.tuning.parallel, spec.tuning.retrain, len(trials),
                          in_flight - elsewhere, False,
                          partial(_trial, study.name, spec, env, ix, constants, varying, run_config),
                          partial(_retrain, study.name, spec, env, ix, representative, constants, varying,
                                  run_config)))
    return out


def _as_stored(config: dict[str, Any]) -> dict[str, Any]:
    """A run config as the database hands it back (JSON: tuples become lists), so configs compare alike."""
    return json.loads(json.dumps(config))


def _trial(study_name: str, spec: Any, env: str, ix: int, constants: dict[str, Any], varying: dict[str, list[Any]],
           run_config: Any, number: int) -> QueuedRun:
    """Trial ``number`` of stream ``ix``, not asked yet: its representative run (the module's docstring), with
    an id and an ensemble of its own that no stored run or ensemble has."""
    from wqe.study.tuning.adapter import first_draw

    params = {**constants, **first_draw(seeds.ask_seed(spec.seed, ix, number), varying)}
    config = _as_stored(run_config(spec, env, SINGLE, "online", seeds.trial_seed(spec.seed, ix, number)))
    check_run(study_name, None, config)
    return QueuedRun(-(1 + 2 * ix * seeds.SEED_BLOCK + number), -(1 + ix * seeds.SEED_BLOCK + number), config,
                     (MemberConfig(**params),))


def _retrain(study_name: str, spec: Any, env: str, ix: int, representative: tuple[int, tuple[Any, ...]] | None,
             constants: dict[str, Any], varying: dict[str, list[Any]], run_config: Any, number: int) -> QueuedRun:
    """Retrain ``number`` of stream ``ix``'s best trial, stood in by its first trial (the module's docstring)."""
    config = _as_stored(run_config(spec, env, SINGLE, "online", seeds.retrain_seed(spec.seed, ix, number)))
    if representative is None:
        first = _trial(study_name, spec, env, ix, constants, varying, run_config, 0)
        representative = (first.ensemble_id, first.members)
    return QueuedRun(-(1 + (2 * ix + 1) * seeds.SEED_BLOCK + number), representative[0], config, representative[1])
