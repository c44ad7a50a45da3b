"""Study specs: one TOML file per named study, validated, expanded into ensembles and runs.

A spec names the env(s), where members come from (preset groups, inline groups, or N random ensembles of M
members sampled from Table 1), the aggregations, the training modes, runs per cell, steps per run, the test
interval, the metric window, and whether to add the best-single baseline. ``runs`` and ``steps`` are a number
or a table per env (``steps = {pendulum = 200000, halfcheetah = 1200000}``).

Seeds: every formula is in :mod:`wqe.study.seeds`. Replicate ``r`` of every cell of a preset or inline group
trains with seed ``seed * 100000 + r`` (common random numbers: the paired comparison between aggregations is
sharper); random ensembles are independent draws, each with its own seeds (``seed * 100000 + k * runs + r``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_validator

from wqe.envs import action_half_range, env_key, internal, named_modules, resolve_env
from wqe.rl import presets
from wqe.rl.config import ConfigError, MemberConfig, describe_validation_error, member_from_dict
from wqe.resources import shipped_folders
from wqe.study.names import ENV_NAME_MAX, nul_field
from wqe.study.sources import InlineMembers, MemberSource, PresetMembers, RandomMembers, StrictModel, TuningSpec
from wqe.study.seeds import SEED_BLOCK, SEED_STRIDE, TRIAL_SEEDS, TUNING_STREAMS, run_seed
from wqe.stored_spec import METRIC_WINDOW
from wqe.vocab import (AGGREGATION_MAX, BEST_SINGLE, FACTORS, RANDOM_PREFIX, SINGLE, Mode, PrecisionName, Strategy,
                       level_text, study_factors, variants)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class SpecError(ValueError):
    """A study spec is malformed; the message is one line naming the file, the field and what is allowed."""


class StudySpec(StrictModel):
    """A validated study spec."""

    description: str = ""
    #: ``ensembles`` (the default): every run is created up front. ``tuning``: tuners (``[tuning]``) tune one
    #: member over the random members' space with Optuna, against the spec's random ensembles.
    kind: Literal["ensembles", "tuning"] = "ensembles"
    tuning: Optional[TuningSpec] = None
    #: Modules to import before the envs are looked up (they register a user's own tasks with gymnasium).
    env_modules: list[str] = Field(default_factory=list)
    envs: list[str] = Field(min_length=1)
    members: MemberSource
    aggregations: list[Strategy] = Field(min_length=1)
    modes: list[Mode] = Field(min_length=1)
    runs: Union[int, dict[str, int]] = 1
    steps: Union[int, dict[str, int]]
    test_interval: int = Field(10, ge=1)
    test_steps: Optional[int] = Field(None, ge=1)
    precision: PrecisionName = "fp32"
    metric_window: int = Field(METRIC_WINDOW, ge=1)
    best_single: bool = False
    #: The equivalence test's margin against the best single member, in return units: one number, or a table
    #: per env (an env left out, like no margin at all: a tenth of |the best single's mean| there).
    equivalence_margin: Union[Annotated[float, Field(gt=0)], dict[str, Annotated[float, Field(gt=0)]], None] = None
    seed: int = Field(0, ge=0, lt=2**31 // SEED_STRIDE)
    #: TD errors for W in each member's scaled reward units (the paper) or in env units; both (a list): every
    #: weighted aggregation runs in each, the env-unit runs labelled ``STRATEGY@env`` (a paired comparison).
    td_units: Union[Literal["scaled", "env"], list[Literal["scaled", "env"]]] = "scaled"

    @field_validator("td_units")
    @classmethod
    def _td_units(cls, v: Any) -> Any:
        if isinstance(v, list) and (len(v) != len(set(v)) or not v):
            raise ValueError("td_units: give each unit once")
        if isinstance(v, list) and v[0] != "scaled" and len(v) > 1:
            raise ValueError('td_units: list "scaled" first (the paper\'s), then "env"')
        return v[0] if isinstance(v, list) and len(v) == 1 else v

    weight_lr: float = Field(1e-4, gt=0)
    member_epsilon: float = Field(0.0, ge=0.0, le=1.0)
    env_options: dict[str, dict[str, Any]] = Field(default_factory=dict)
    #: Run settings crossed with the aggregations on common seeds: name -> levels, e.g. ``weight_lr = [1e-4, 1e-3]``
    #: (:data:`wqe.vocab.FACTORS`). The first level is the baseline, unlabelled; each other level's runs are
    #: labelled ``STRATEGY@NAME=VALUE`` in every table (:func:`wqe.vocab.variants`).
    factors: dict[str, list[Any]] = Field(default_factory=dict)

    @field_validator("factors")
    @classmethod
    def _factors(cls, v: dict[str, Any]) -> dict[str, list[Any]]:
        out: dict[str, list[Any]] = {}
        for name, levels in v.items():
            if name not in FACTORS:
                raise ValueError(f"factors.{name}: not a factor; a factor is one of {', '.join(FACTORS)} (the run "
                                 "settings that runs of one pack may differ in)")
            if not isinstance(levels, list) or not levels:
                raise ValueError(f"factors.{name}: give a non-empty list of levels")
            out[name] = [_factor_level(name, x) for x in levels]
            if len({level_text(x) for x in out[name]}) != len(out[name]):
                raise ValueError(f"factors.{name}: give each level once")
            if name == "td_units" and len(out[name]) > 1 and out[name][0] != "scaled":
                raise ValueError('factors.td_units: list "scaled" first (the paper\'s), then "env"')
        return out

    def factor_levels(self) -> dict[str, list[Any]]:
        """The study's factors, name -> levels, the first the baseline (a td_units list among them, last)."""
        return study_factors(self.factors, self.td_units)

    def variants(self, mode: str | None = None) -> list[tuple[str, str, dict[str, Any]]]:
        """(label, strategy, factor settings) of every cell variant (in ``mode``: :func:`wqe.vocab.variants`)."""
        return variants(list(self.aggregations), self.factor_levels(), mode)

    def aggregation_labels(self) -> list[str]:
        """The aggregation labels of the study's cells: the strategies, and each factor level's variants."""
        return [label for label, _, _ in self.variants()]

    def baseline(self) -> dict[str, Any]:
        """The run settings the factors vary, at the baseline: each factor's first level (a td_units list's
        "scaled"), else the spec's field."""
        levels = self.factor_levels()
        return {n: levels[n][0] if n in levels else getattr(self, n) for n in FACTORS}

    @model_validator(mode="before")
    @classmethod
    def _baselines(cls, data: Any) -> Any:
        # A factor's field is its first level, so a stored spec (every field dumped) reads back the same; a field
        # the spec sets to anything else as well is a contradiction. Malformed factors: the field validator's.
        if not isinstance(data, dict) or not isinstance(data.get("factors"), dict):
            return data
        data = dict(data)
        for name, levels in data["factors"].items():
            if name not in FACTORS or not isinstance(levels, list) or not levels:
                continue
            if name in data and data[name] != levels[0]:
                raise ValueError(f"{name} = {data[name]!r} contradicts factors.{name} = {levels!r}: a factor's first "
                                 "level is the baseline; give the levels in [factors] only")
            data[name] = levels[0]
        return data

    @field_validator("envs")
    @classmethod
    def _envs(cls, v: list[str], info: ValidationInfo) -> list[str]:
        modules = info.data.get("env_modules", ())
        if info.context and info.context.get("imports") is False:  # checked without importing anything:
            # a task that needs no module is looked up, one that needs a module only named
            keys = [env_key(e) if named_modules([e], modules) else resolve_env(e).key for e in v]
        else:
            keys = [resolve_env(e, modules).key for e in v]
        for key in keys:
            if len(key) > ENV_NAME_MAX:
                raise ValueError(f"env {key!r}: {len(key)} characters, at most {ENV_NAME_MAX} allowed")
        if len(set(keys)) != len(keys):
            raise ValueError("each env may appear only once")
        return keys

    @field_validator("aggregations")
    @classmethod
    def _aggregations(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("each aggregation may appear only once")
        return v

    @field_validator("modes")
    @classmethod
    def _modes(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("each mode may appear only once")
        return v

    @model_validator(mode="after")
    def _cross(self) -> "StudySpec":
        for name in ("runs", "steps"):
            value = getattr(self, name)
            per_env = value if isinstance(value, dict) else {e: value for e in self.envs}
            missing = [e for e in self.envs if e not in per_env]
            extra = [e for e in per_env if e not in self.envs]
            if missing or extra:
                raise ValueError(f"{name} must give a value for exactly the envs {self.envs}"
                                 f" (missing {missing}, extra {extra})")
            if any((not isinstance(n, int)) or n < 1 for n in per_env.values()):
                raise ValueError(f"{name} must be positive integers")
        if isinstance(self.members, PresetMembers) and set(self.members.groups) - set(presets.GENERIC_GROUPS):
            for e in self.envs:
                if e not in presets.preset_envs():
                    raise ValueError(f"env {e!r} has no preset groups (presets exist for "
                                     f"{', '.join(presets.preset_envs())}): use random, inline or paper-good "
                                     "members")
        if isinstance(self.members, RandomMembers):
            most = self.members.ensembles * max(self.runs_for(e) for e in self.envs)
            if most > SEED_STRIDE:
                raise ValueError(f"random ensembles x runs = {most} needs more than the {SEED_STRIDE} seeds of "
                                 "one study seed")
        inline_best = isinstance(self.members, InlineMembers) and self.members.best_single is not None
        if self.best_single and not inline_best and (not isinstance(self.members, PresetMembers)
                                                     or any(e not in presets.preset_envs() for e in self.envs)):
            raise ValueError("best_single needs preset members (it is the preset's good member alone) or, with "
                             "inline members, the member itself as [members.best_single]")
        if inline_best and not self.best_single:
            raise ValueError("members.best_single is the baseline of best_single = true: set that too")
        if self.equivalence_margin is not None and not self.best_single:
            raise ValueError("equivalence_margin is the margin of the test against the best single member: set "
                             "best_single = true too")
        if isinstance(self.equivalence_margin, dict) and set(self.equivalence_margin) - set(self.envs):
            raise ValueError(f"equivalence_margin names envs not in the study: "
                             f"{sorted(set(self.equivalence_margin) - set(self.envs))}")
        if self.kind == "tuning":
            if self.tuning is None:
                raise ValueError("a tuning study needs a [tuning] table (tuners, trials, ...)")
            if not isinstance(self.members, RandomMembers):
                raise ValueError("a tuning study compares against random ensembles drawn from the tuned space: "
                                 "members.source must be \"random\"")
            if len(self.envs) != 1:
                raise ValueError("a tuning study tunes on one env")
            if self.best_single:
                raise ValueError("best_single is for preset groups, not tuning studies")
            if self.factors:
                raise ValueError("factors cross run settings with the aggregations of ensemble studies; a tuning "
                                 "study tunes one member (give weight_lr, member_epsilon, td_units as fields)")
            t = self.tuning
            if len(t.tuners) * t.seeds > TUNING_STREAMS or t.trials >= SEED_BLOCK:
                raise ValueError(f"tuners x seeds must be at most {TUNING_STREAMS} and trials below {SEED_BLOCK} "
                                 "(each tuner seed's trials take seeds of their own)")
            if self.members.ensembles * self.runs_for(self.envs[0]) > TRIAL_SEEDS:
                raise ValueError(f"random ensembles x runs must be at most {TRIAL_SEEDS} in a tuning study")
        elif self.tuning is not None:
            raise ValueError("a [tuning] table needs kind = \"tuning\"")
        long = [a for a in self.aggregation_labels() if len(a) > AGGREGATION_MAX]
        if long:
            raise ValueError(f"aggregation label {long[0]!r}: {len(long[0])} characters, at most {AGGREGATION_MAX}")
        bad_opts = [e for e in self.env_options if e not in self.envs]
        if bad_opts:
            raise ValueError(f"env_options names envs not in the study: {bad_opts}")
        return self

    def runs_for(self, env: str) -> int:
        """Runs (seeds) per cell for ``env``."""
        return self.runs[env] if isinstance(self.runs, dict) else self.runs

    def steps_for(self, env: str) -> int:
        """Training steps per run for ``env``."""
        return self.steps[env] if isinstance(self.steps, dict) else self.steps


def _factor_level(name: str, value: Any) -> Any:
    """One level of factor ``name``, checked as the run setting it is (a ValueError naming what is allowed)."""
    if name == "td_units":
        if value not in ("scaled", "env"):
            raise ValueError(f"factors.td_units: {value!r} is not a TD unit (scaled or env)")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value or abs(value) == float("inf"):
        raise ValueError(f"factors.{name}: {value!r} is not a finite number")
    if name == "weight_lr" and not value > 0:
        raise ValueError(f"factors.weight_lr: {value!r} must be above 0")
    if name == "member_epsilon" and not 0 <= value <= 1:
        raise ValueError(f"factors.member_epsilon: {value!r} must be within [0, 1]")
    return float(value)


def parse_spec(text: str, where: str = "study spec", allow_env_modules: bool = False) -> StudySpec:
    """Parse and validate TOML text; any problem is a SpecError with one line (:func:`validate_spec`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SpecError(f"{where}: not valid TOML: {err}") from None
    return validate_spec(data, where, allow_env_modules)


def validate_spec(data: dict[str, Any], where: str = "study spec", allow_env_modules: bool = False,
                  imports: bool = True) -> StudySpec:
    """Validate a spec dict (already parsed), including every inline member. Everything is checked before any
    task's module is imported; a module outside wqe is imported only with ``allow_env_modules`` (a spec is
    code: docs/studies.md, Trust model). ``imports=False``: nothing is imported and the tasks are not looked
    up (a stored spec, checked when it was created)."""
    nul = nul_field(data)
    if nul:  # PostgreSQL stores no NUL character
        raise SpecError(f"{where}: field {nul!r}: a NUL character is not allowed")
    spec = _validate(data, where, {"imports": False})
    if not imports:
        return spec
    foreign = [m for m in named_modules(spec.envs, spec.env_modules) if not internal(m)]
    if foreign and not allow_env_modules:
        raise SpecError(f"{where}: the spec names env module(s) {', '.join(map(repr, foreign))}, which run as code "
                        "when imported: pass --allow-env-modules if you trust them")
    return _validate(data, where, None)


def _validate(data: dict[str, Any], where: str, context: dict[str, Any] | None) -> StudySpec:
    # The spec validated (``context`` {"imports": False}: its tasks not looked up), then its inline members.
    if not isinstance(data, dict):
        raise SpecError(f"{where}: a spec is a table of fields, not {type(data).__name__}")
    try:
        spec = StudySpec.model_validate(data, context=context)
    except ValidationError as err:
        raise SpecError(describe_validation_error(err, where)) from None
    except TypeError as err:
        raise SpecError(f"{where}: {err}") from None
    if isinstance(spec.members, InlineMembers):
        if spec.members.best_single is not None:
            try:
                member_from_dict({**spec.members.defaults, **spec.members.best_single}, f"{where}: members.best_single")
            except ConfigError as err:
                raise SpecError(str(err)) from None
        for gname, rows in spec.members.groups.items():
            if not rows:
                raise SpecError(f"{where}: field 'members.groups.{gname}': a group needs at least one member")
            for i, row in enumerate(rows):
                try:
                    member_from_dict({**spec.members.defaults, **row}, f"{where}: members.groups.{gname}[{i}]")
                except ConfigError as err:
                    raise SpecError(str(err)) from None
    return spec


def check_envs(spec: StudySpec, where: str = "study spec") -> None:
    """Construct each of the study's tasks once (with its options), so a task that cannot be made or has spaces
    wqe does not support is a SpecError at creation, not a failed run later."""
    from wqe.envs import EnvError, make_env

    for env in spec.envs:
        try:
            make_env(env, spec.env_modules, **spec.env_options.get(env, {})).close()
        except EnvError as err:
            raise SpecError(f"{where}: {err}") from None


def apply_overrides(spec: StudySpec, steps: int | None = None, runs: int | None = None,
                    allow_env_modules: bool = False) -> StudySpec:
    """A copy of ``spec`` with ``--steps``/``--runs`` applied to every env."""
    update: dict[str, Any] = {}
    if steps is not None:
        update["steps"] = steps
    if runs is not None:
        update["runs"] = runs
    if not update:
        return spec
    return validate_spec({**spec.model_dump(), **update}, "overrides", allow_env_modules)


@dataclass
class EnsemblePlan:
    """One ensemble to create: env, group name, resolved members."""

    env: str
    group: str
    members: list[MemberConfig]


@dataclass
class RunPlan:
    """One run to queue."""

    ensemble: int  # index into the ensemble plans
    env: str
    group: str
    aggregation: str
    mode: str
    replicate: int
    seed: int
    config: dict[str, Any]


def run_config(spec: StudySpec, env: str, aggregation: str, mode: str, seed: int) -> dict[str, Any]:
    """The TrainConfig fields of one of the study's runs (a single member's runs: ``best_single``/``single``, at the
    baseline); ``aggregation`` is a label of :meth:`StudySpec.variants`, its factor levels applied."""
    settings, strategy = spec.baseline(), "softmax_tderror"  # a single member's runs: no vote, W unused
    for label, strat, levels in spec.variants(mode):
        if label == aggregation:
            settings, strategy = {**settings, **levels}, strat
            break
    else:
        if aggregation not in (BEST_SINGLE, SINGLE):
            raise ValueError(f"{aggregation!r} in mode {mode!r} is not a cell of this study: one of "
                             f"{', '.join(v[0] for v in spec.variants(mode))}, {BEST_SINGLE} or {SINGLE}")
    return dict(env=env, aggregation=strategy, mode=mode, steps=spec.steps_for(env), seed=seed,
                test_interval=spec.test_interval, test_steps=spec.test_steps, env_modules=tuple(spec.env_modules),
                precision=spec.precision, metric_window=spec.metric_window, weight_lr=settings["weight_lr"],
                td_units=settings["td_units"], member_epsilon=settings["member_epsilon"],
                env_options=spec.env_options.get(env, {}))


def expand(spec: StudySpec) -> tuple[list[EnsemblePlan], list[RunPlan]]:
    """Resolve every ensemble (sampling random ones) and every run of the study."""
    from wqe.study.sampling import sample_ensembles

    ensembles: list[EnsemblePlan] = []
    m = spec.members
    for env in spec.envs:
        if isinstance(m, PresetMembers):
            half = (action_half_range(env, spec.env_modules, **spec.env_options.get(env, {}))
                    if {"modern", "mixed"} & set(m.groups) else 1.0)
            ensembles += [EnsemblePlan(env, g, presets.group(env, g, half)) for g in m.groups]
        elif isinstance(m, InlineMembers):
            ensembles += [EnsemblePlan(env, g, [MemberConfig(**{**m.defaults, **row}) for row in rows])
                          for g, rows in m.groups.items()]
        else:
            drawn = sample_ensembles(m.ensembles, m.size, m.sampler, m.seed + spec.envs.index(env), m.batch_draw,
                                     m.space)
            width = len(str(m.ensembles))
            ensembles += [EnsemblePlan(env, f"{RANDOM_PREFIX}{k:0{width}d}", members) for k, members in enumerate(drawn)]
    runs: list[RunPlan] = []

    random = isinstance(m, RandomMembers)
    first_of_env = {}
    for ix, plan in enumerate(ensembles):
        first_of_env.setdefault(plan.env, ix)

    def add(ix: int, plan: EnsemblePlan, aggregation: str, mode: str) -> None:
        n_runs = spec.runs_for(plan.env)
        # Random ensembles are independent draws: each its own seeds. Preset and inline groups share them.
        draw = ix - first_of_env[plan.env] if random and plan.group != BEST_SINGLE else 0
        for r in range(n_runs):
            seed = run_seed(spec.seed, r, draw, n_runs)
            cfg = run_config(spec, plan.env, aggregation, mode, seed)
            runs.append(RunPlan(ix, plan.env, plan.group, aggregation, mode, r, seed, cfg))

    n_main = len(ensembles)
    in_mode = {mode: {v[0] for v in spec.variants(mode)} for mode in spec.modes}  # online-only levels: online
    cells = [(label, mode) for label in spec.aggregation_labels() for mode in spec.modes if label in in_mode[mode]]
    for ix in range(n_main):
        for aggregation, mode in cells:
            add(ix, ensembles[ix], aggregation, mode)
    if spec.best_single:
        for env in spec.envs:
            if isinstance(m, InlineMembers):
                baseline = [MemberConfig(**{**m.defaults, **m.best_single})]
            else:
                baseline = presets.group(env, BEST_SINGLE)
            ensembles.append(EnsemblePlan(env, BEST_SINGLE, baseline))
            # One member acts the same in both modes: one set of runs serves every mode's baseline.
            add(len(ensembles) - 1, ensembles[-1], BEST_SINGLE, "online")
    return ensembles, runs


def find_spec(name: str) -> Path:
    """Locate a spec: a path, else ``./studies/NAME.toml``, else the specs shipped with wqe."""
    candidates = [Path(name)] if name.endswith(".toml") else []
    stem = Path(name).stem if name.endswith(".toml") else name
    candidates += [Path.cwd() / "studies" / f"{stem}.toml", *(d / f"{stem}.toml" for d in shipped_spec_dirs())]
    for c in candidates:
        if c.is_file():
            return c
    known = sorted({p.stem for d in [Path.cwd() / "studies", *shipped_spec_dirs()] if d.is_dir()
                    for p in d.glob("*.toml")})
    raise SpecError(f"no study spec {name!r}: known specs are {', '.join(known) or 'none'}")


def shipped_spec_dirs() -> list[Path]:
    """Folders holding the specs that come with wqe: the repo's ``studies/``, or the wheel's ``wqe.assets.studies``."""
    return shipped_folders("studies")
