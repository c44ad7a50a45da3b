"""The Optuna adapter: the one module of the tuning package (and of ``study copy``) that touches Optuna.

Everything wqe asks of Optuna goes through here: its RDB storage on the study's database, the samplers and
pruners a tuner name stands for, creating, loading, copying and deleting a stream's Optuna study, asking and
telling trials, reporting a running trial's performance to its pruner, and reading a trial's storage id. The
rest of the package holds plain numbers, names and :class:`AskedTrial` records, so an Optuna upgrade changes
this file only.

Optuna is imported and quieted once, when this module is first imported (the tuning package is imported only
where a tuning study is created, advanced, watched or copied): its INFO lines would flood every worker's
log, and its experimental features (TPE's constant liar in older versions) warn on every use.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import optuna
from optuna.distributions import CategoricalDistribution
from optuna.trial import TrialState
from sqlalchemy.orm import Session

from wqe.study.errors import TuningError
from wqe.study.spec import StudySpec

optuna.logging.set_verbosity(optuna.logging.WARNING)
warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)

#: What an ended trial run tells Optuna (``tuning_runs.state``) -> Optuna's trial state.
STATES = {"complete": TrialState.COMPLETE, "failed": TrialState.FAIL, "pruned": TrialState.PRUNED}

_STORAGES: dict[str, optuna.storages.RDBStorage] = {}


class AskedTrial(NamedTuple):
    """A trial Optuna asked: its number in the stream, its storage id and the parameters it sampled."""

    number: int
    trial_id: int
    params: dict[str, Any]


def storage_url(session: Session) -> str:
    """The study database's URL (Optuna's storage lives on the same one)."""
    return session.get_bind().url.render_as_string(hide_password=False)


def optuna_storage(url: str) -> optuna.storages.RDBStorage:
    """Optuna's RDB storage on ``url`` (one per process and URL)."""
    if url not in _STORAGES:
        kwargs: dict[str, Any] = {"pool_pre_ping": True}
        if url.startswith("sqlite"):
            kwargs = {"connect_args": {"timeout": 30}}  # workers write the same file: wait for the lock
        _STORAGES[url] = optuna.storages.RDBStorage(url, engine_kwargs=kwargs)
    return _STORAGES[url]


def split_tuner(tuner: str) -> tuple[str, str | None]:
    """``tpe+hyperband`` -> (``tpe``, ``hyperband``)."""
    sampler, _, pruner = tuner.partition("+")
    return sampler, pruner or None


def make_sampler(tuner: str, seed: int, spec: StudySpec) -> optuna.samplers.BaseSampler:
    """The Optuna sampler of ``tuner`` seeded with ``seed`` (TPE with the constant liar: a batch spreads out)."""
    kind, _ = split_tuner(tuner)
    if kind == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=spec.tuning.startup(), constant_liar=True)


def make_pruner(tuner: str, spec: StudySpec) -> optuna.pruners.BasePruner:
    """The Optuna pruner of ``tuner`` (NopPruner without one), in environment steps."""
    _, kind = split_tuner(tuner)
    steps = spec.steps_for(spec.envs[0])
    t = spec.tuning
    low = t.min_resource or max(1, steps // 9)
    if kind == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=low, max_resource=steps, reduction_factor=t.reduction_factor)
    if kind == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=low, reduction_factor=t.reduction_factor)
    return optuna.pruners.NopPruner()


def trial_id(trial: optuna.trial.Trial | optuna.trial.FrozenTrial) -> int:
    """The storage's id of a trial (wqe stores it, so that a worker can open the trial to report to)."""
    # Optuna has no public accessor: Trial and FrozenTrial keep the id as ``_trial_id`` (optuna-dashboard reads
    # it the same way). The public route, storage.get_trial_id_from_study_id_trial_number(study id, number),
    # gives the same id for two more queries per trial. So the private attribute is read here and nowhere else.
    return trial._trial_id


def study_names(url: str) -> set[str]:
    """The names of every Optuna study in the database at ``url``."""
    return {s.study_name for s in optuna.get_all_study_summaries(optuna_storage(url))}


def create_stream(url: str, name: str, pruner: optuna.pruners.BasePruner) -> None:
    """Create the Optuna study ``name`` (maximising); TuningError if the database already holds one."""
    try:
        optuna.create_study(storage=optuna_storage(url), study_name=name, direction="maximize", pruner=pruner)
    except optuna.exceptions.DuplicatedStudyError:
        raise TuningError(f"the database already holds an Optuna study {name!r}: create the wqe study "
                          "under another name (--name)") from None


def load_stream(url: str, name: str, pruner: optuna.pruners.BasePruner | None = None) -> optuna.Study:
    """The Optuna study ``name`` on ``url`` with ``pruner`` (its sampler is set for each ask)."""
    return optuna.load_study(study_name=name, storage=optuna_storage(url), pruner=pruner)


def ask(study: optuna.Study, sampler: optuna.samplers.BaseSampler, space: dict[str, list[Any]]) -> AskedTrial:
    """Ask ``study`` for a trial with ``sampler`` over ``space`` (name -> allowed values, categorical)."""
    study.sampler = sampler
    trial = study.ask({k: CategoricalDistribution(v) for k, v in space.items()})
    return AskedTrial(trial.number, trial_id(trial), trial.params)


def first_draw(seed: int, space: dict[str, list[Any]]) -> dict[str, Any]:
    """The parameters a random sampler seeded with ``seed`` asks over ``space`` (name -> allowed values) on a
    study with no history, kept in memory (nothing is stored): what random search asks for a trial whose ask
    seed is ``seed``, and what TPE asks in its random startup trials (its startup draws are a random sampler's
    with its own seed)."""
    return ask(optuna.create_study(direction="maximize"), optuna.samplers.RandomSampler(seed=seed), space).params


def tell(study: optuna.Study, number: int, state: str, value: float | None = None) -> None:
    """Tell trial ``number`` it ended in ``state`` (a key of :data:`STATES`; ``value`` if complete); a trial
    Optuna already holds finished is skipped (a tell that was cut off before wqe recorded it)."""
    study.tell(number, value if state == "complete" else None, state=STATES[state], skip_if_finished=True)


def asked_count(study: optuna.Study) -> int:
    """How many trials ``study`` has asked (in any state)."""
    return len(study.get_trials(deepcopy=False))


def running_trials(study: optuna.Study) -> list[AskedTrial]:
    """The trials of ``study`` that Optuna holds as running, in order."""
    return [AskedTrial(ft.number, trial_id(ft), ft.params)
            for ft in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))]


def completed_trials(study: optuna.Study) -> list[tuple[int, float]]:
    """(number, value) of each COMPLETE trial of ``study``, in order."""
    return [(ft.number, ft.value) for ft in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]


def ended_trials(url: str, name: str) -> list[int]:
    """The numbers of the trials of Optuna study ``name`` that are no longer running, in order."""
    return [ft.number for ft in load_stream(url, name).get_trials(deepcopy=False) if ft.state != TrialState.RUNNING]


def open_trial(url: str, name: str, stored_id: int, pruner: optuna.pruners.BasePruner) -> optuna.trial.Trial:
    """The running trial ``stored_id`` of the Optuna study ``name``, to report to (a worker's trial watch)."""
    return optuna.trial.Trial(load_stream(url, name, pruner), stored_id)


def report(trial: optuna.trial.Trial, value: float, step: int) -> bool:
    """Report ``value`` at environment step ``step``; whether the pruner stops the trial here."""
    trial.report(value, step)
    return bool(trial.should_prune())


def copy_stream(name: str, from_url: str, to_url: str) -> dict[int, int]:
    """Copy Optuna study ``name`` with Optuna's ``copy_study``; its trial number -> trial id at ``to_url``."""
    optuna.copy_study(from_study_name=name, from_storage=optuna_storage(from_url),
                      to_storage=optuna_storage(to_url), to_study_name=name)
    return {ft.number: trial_id(ft) for ft in load_stream(to_url, name).get_trials(deepcopy=False)}


def delete_stream(url: str, name: str) -> None:
    """Delete Optuna study ``name`` (nothing if it was never created)."""
    try:
        optuna.delete_study(study_name=name, storage=optuna_storage(url))
    except KeyError:
        pass
