"""The tables of a study spec besides its top level: where the members come from, and a tuning study's tuners.

:mod:`wqe.study.spec` validates the whole spec with these; each is a pydantic model that refuses unknown fields.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator

from wqe.rl.config import ConfigError, member_from_dict
from wqe.study.names import GROUP_NAME_MAX, name_problem


class StrictModel(BaseModel):
    """A spec table: unknown fields refused, values frozen, no inf or NaN."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class PresetMembers(StrictModel):
    """Members from the paper's preset groups (``platform presets``)."""

    source: Literal["presets"]
    #: modern and paper-good are generic (any task); the others need a task with presets.
    groups: list[Literal["3good", "1good1bad", "1good2bad", "1good3bad", "1good7bad", "mixed", "modern",
                         "paper-good"]] = Field(min_length=1)


class InlineMembers(StrictModel):
    """Member groups written in the spec: ``[members.groups]`` name -> list of member tables."""

    source: Literal["inline"]
    groups: dict[str, list[dict[str, Any]]] = Field(min_length=1)
    defaults: dict[str, Any] = Field(default_factory=dict)
    #: The study's ``best_single`` baseline: this member alone (with the defaults), e.g. the groups' good one.
    best_single: Optional[dict[str, Any]] = None

    @field_validator("groups")
    @classmethod
    def _group_names(cls, v: dict[str, Any]) -> dict[str, Any]:
        for gname in v:
            problem = name_problem(gname, GROUP_NAME_MAX)
            if problem:
                raise ValueError(f"group name {gname!r}: {problem}")
        return v


class RandomMembers(StrictModel):
    """N random ensembles of M members drawn from the Table 1 space by an Optuna sampler."""

    source: Literal["random"]
    ensembles: int = Field(ge=1, le=10_000)
    size: int = Field(ge=1, le=64)
    sampler: Literal["random", "sobol", "halton"] = "random"
    seed: int = Field(0, ge=0, lt=2**31)
    #: replay_steps and minibatch: drawn once per ensemble (the authors' code has one pair per experiment, so
    #: every member of an ensemble updates at the same rate), or per member.
    batch_draw: Literal["ensemble", "member"] = "ensemble"
    #: Replaces entries of the Table 1 space (name -> allowed values; one value: a constant), e.g. smaller
    #: hidden layers for a scaled-down study, or ``algo = ["td3"]``. A tuning study tunes over the same space.
    space: dict[str, list[Any]] = Field(default_factory=dict)

    @field_validator("space")
    @classmethod
    def _space(cls, v: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for name, values in v.items():
            if name in ("label", "role"):
                raise ValueError(f"space.{name}: not a hyperparameter")
            if not isinstance(values, list) or not values:
                raise ValueError(f"space.{name}: give a non-empty list of allowed values")
            for value in values:
                try:
                    member_from_dict({name: value}, f"space.{name}")
                except ConfigError as err:
                    raise ValueError(str(err).split(": ", 1)[-1]) from None
        return v


#: A tuner is a sampler, optionally with a pruner on the intermediate test returns: ``tpe``, ``random``,
#: ``tpe+hyperband``, ``random+successive_halving``...
TUNER_SAMPLERS = ("tpe", "random")
TUNER_PRUNERS = ("hyperband", "successive_halving")


class TuningSpec(StrictModel):
    """How a tuning study tunes one member over its space with Optuna (``kind = "tuning"``)."""

    tuners: list[str] = Field(min_length=1)
    #: Independent tuner seeds per tuner: the CI of a tuning curve is over them.
    seeds: int = Field(5, ge=1, le=20)
    #: Trials each tuner seed runs (its budget, in runs of ``steps`` environment steps).
    trials: int = Field(ge=1, le=1000)
    #: Trials of one tuner seed in flight at once: it asks a batch of this many, and the next batch once all
    #: are told (TPE's constant liar spreads a batch).
    parallel: int = Field(1, ge=1, le=64)
    #: Fresh seeds the best configuration of each tuner seed is retrained on (selection bias).
    retrain: int = Field(5, ge=0, le=100)
    #: TPE's random trials before it models (Optuna's default is 10; None: min(10, max(2, trials // 3))).
    startup_trials: Optional[int] = Field(None, ge=0)
    #: Pruners: the environment steps before the first rung (None: steps // 9), and the reduction factor.
    min_resource: Optional[int] = Field(None, ge=1)
    reduction_factor: int = Field(3, ge=2)

    @field_validator("tuners")
    @classmethod
    def _tuners(cls, v: list[str]) -> list[str]:
        for t in v:
            sampler, _, pruner = t.partition("+")
            if sampler not in TUNER_SAMPLERS or (pruner and pruner not in TUNER_PRUNERS):
                raise ValueError(f"unknown tuner {t!r}: a sampler ({', '.join(TUNER_SAMPLERS)}), optionally "
                                 f"'+' a pruner ({', '.join(TUNER_PRUNERS)}), e.g. tpe+hyperband")
        if len(set(v)) != len(v):
            raise ValueError("each tuner may appear only once")
        return v

    def startup(self) -> int:
        """TPE's random startup trials."""
        return self.startup_trials if self.startup_trials is not None else min(10, max(2, self.trials // 3))


MemberSource = Annotated[Union[PresetMembers, InlineMembers, RandomMembers], Field(discriminator="source")]
