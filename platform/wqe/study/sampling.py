"""Random ensembles from the Table 1 space, drawn by Optuna's samplers (seeded, so reproducible).

Every hyperparameter with more than one allowed value becomes an integer index into its value list, so the
quasi-random samplers (Sobol, Halton) cover the grid evenly; single-valued ones are constants.
"""

from __future__ import annotations

import warnings

from wqe.rl.config import MemberConfig
from wqe.rl.presets import RANDOM_SIZE, SEARCH_SPACE, preset_envs
from wqe.rl.presets import group as preset_group


def _sampler(kind: str, seed: int):  # noqa: ANN202
    import optuna

    if kind == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if kind in ("sobol", "halton"):
        return optuna.samplers.QMCSampler(qmc_type=kind, scramble=True, seed=seed,
                                          warn_independent_sampling=False, warn_asynchronous_seeding=False)
    raise ValueError(f"unknown sampler {kind!r}: choose random, sobol or halton")


#: The hyperparameters that set a member's update schedule; ``batch_draw = "ensemble"`` draws them per ensemble.
BATCH_FIELDS = ("replay_steps", "minibatch")


def search_space(overrides: dict | None = None) -> dict[str, tuple]:
    """Paper Table 1's space (``wqe.rl.presets.SEARCH_SPACE``) with a spec's ``space`` entries replacing or
    adding to it (name -> allowed values)."""
    return {**SEARCH_SPACE, **{k: tuple(v) for k, v in (overrides or {}).items()}}


def sample_members(n: int, sampler: str = "random", seed: int = 0, space: dict | None = None) -> list[MemberConfig]:
    """Draw ``n`` member configs from paper Table 1 (or ``space``'s changes to it)."""
    return [MemberConfig(**p) for p in _draw(n, sampler, seed, search_space(space))]


def _draw(n: int, sampler: str, seed: int, space: dict) -> list[dict]:
    """``n`` dicts of hyperparameters from ``space`` (name -> allowed values)."""
    import optuna
    from optuna.distributions import IntDistribution

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    varying = {k: v for k, v in space.items() if len(v) > 1}
    constants = {k: v[0] for k, v in space.items() if len(v) == 1}
    dists = {k: IntDistribution(0, len(v) - 1) for k, v in varying.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study = optuna.create_study(sampler=_sampler(sampler, seed))
        if sampler != "random":
            # QMCSampler infers its search space from a first, independently sampled trial: discard it.
            study.tell(study.ask(dists), 0.0)
        out = []
        for i in range(n):
            trial = study.ask(dists)
            params = {k: varying[k][trial.params[k]] for k in varying}
            out.append({**constants, **params, "label": f"random #{i}"})
            study.tell(trial, 0.0)
    return out


def sample_ensembles(n_ensembles: int, size: int, sampler: str = "random", seed: int = 0,
                     batch_draw: str = "ensemble", space: dict | None = None) -> list[list[MemberConfig]]:
    """``n_ensembles`` ensembles of ``size`` members each, from one seeded sampler stream.

    ``batch_draw = "ensemble"``: replay_steps and minibatch are drawn once per ensemble (from a second seeded
    stream) and shared by its members, as in the authors' code; ``"member"`` draws them per member."""
    if batch_draw not in ("ensemble", "member"):
        raise ValueError(f"unknown batch_draw {batch_draw!r}: choose ensemble or member")
    full = search_space(space)
    if batch_draw == "member":
        flat = sample_members(n_ensembles * size, sampler, seed, space)
    else:
        per_member = {k: v for k, v in full.items() if k not in BATCH_FIELDS}
        schedules = _draw(n_ensembles, sampler, seed + 2**31, {k: full[k] for k in BATCH_FIELDS})
        rows = _draw(n_ensembles * size, sampler, seed, per_member)
        flat = [MemberConfig(**{**row, **{k: schedules[i // size][k] for k in BATCH_FIELDS}})
                for i, row in enumerate(rows)]
    ensembles = [flat[k * size:(k + 1) * size] for k in range(n_ensembles)]
    return [[m.model_copy(update={"label": f"#{j} {m.short()}"}) for j, m in enumerate(e)] for e in ensembles]


def members_for(env_key: str, group: str | None = None, seed: int = 0, size: int = RANDOM_SIZE,
                action_half_range: float = 1.0) -> tuple[str, list[MemberConfig]]:
    """The group a run of ``env_key`` uses and its members: ``group``, or by default the paper's 1good3bad
    where the task has presets and ``modern`` elsewhere. ``random``: ``size`` members drawn from Table 1
    with ``seed``. (A random draw can be all bad members: seed 0 draws four softmax members, so it is the
    premise to test in a study, not a default to learn with.)"""
    if group is None:
        group = "1good3bad" if env_key in preset_envs() else "modern"
    if group == "random":
        return group, sample_ensembles(1, size, "random", seed)[0]
    return group, preset_group(env_key, group, action_half_range)
