"""A stored study spec, read through types: :class:`StoredSpec`, torch-free and gymnasium-free.

:mod:`wqe.study.spec` validates a spec when a study is created (that needs the envs, so gymnasium and the
presets) and the store keeps it as JSON (``wqe_studies.spec``). Whatever reads a stored study (the analysis
tables, the report, the status, the dashboard) reads that JSON through this view instead of indexing the
dict: each field is named and typed here once, and the defaults of the fields a spec may leave out are
defined here once, the same as :class:`wqe.study.spec.StudySpec`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping, Optional, Protocol

from wqe.vocab import ENV_TD, study_factors, variant_suffix, variants

#: The tests a run's performance averages when the spec does not say (``metric_window``; paper Section 4).
METRIC_WINDOW = 20
ENSEMBLES, TUNING = "ensembles", "tuning"  # the study kinds
RANDOM_SOURCE = "random"  # members.source of random-ensemble studies


class _HasSpec(Protocol):
    spec: Mapping[str, Any]


def _per_env(value: Any, envs: tuple[str, ...]) -> Mapping[str, int]:
    """``runs`` or ``steps`` as a value per env (a spec gives one number, or a table per env)."""
    per_env = dict(value) if isinstance(value, Mapping) else {e: value for e in envs}
    return MappingProxyType({e: int(n) for e, n in per_env.items()})


def _margins(value: Any, envs: tuple[str, ...]) -> Mapping[str, Optional[float]]:
    """``equivalence_margin`` per env: one number for every env, a table per env, or none (None each)."""
    per_env = dict(value) if isinstance(value, Mapping) else {e: value for e in envs}
    return MappingProxyType({e: None if per_env.get(e) is None else float(per_env[e]) for e in envs})


@dataclass(frozen=True)
class StoredTuning:
    """A tuning study's ``[tuning]`` table (:class:`wqe.study.sources.TuningSpec`)."""

    tuners: tuple[str, ...]
    seeds: int
    trials: int
    parallel: int
    retrain: int
    startup_trials: Optional[int]
    min_resource: Optional[int]
    reduction_factor: int

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "StoredTuning":
        """The view of a stored ``tuning`` table."""
        return cls(tuners=tuple(d["tuners"]), seeds=int(d.get("seeds", 5)), trials=int(d["trials"]),
                   parallel=int(d.get("parallel", 1)), retrain=int(d.get("retrain", 5)),
                   startup_trials=d.get("startup_trials"), min_resource=d.get("min_resource"),
                   reduction_factor=int(d.get("reduction_factor", 3)))


@dataclass(frozen=True)
class StoredSpec:
    """The fields of a stored spec that its readers use, typed; ``runs`` and ``steps`` per env."""

    kind: str
    description: str
    envs: tuple[str, ...]
    members_source: str
    aggregations: tuple[str, ...]  # the strategies, as the spec lists them
    modes: tuple[str, ...]
    runs: Mapping[str, int]
    steps: Mapping[str, int]
    metric_window: int
    td_units: tuple[str, ...]
    #: ``[factors]``: run settings crossed with the aggregations, name -> levels (the first the baseline).
    factors: Mapping[str, tuple[Any, ...]]
    best_single: bool
    #: The equivalence test's margin per env in return units; None: the default (a fraction of the best single's
    #: mean, :data:`wqe.analysis.tables.EQUIVALENCE_FRACTION`).
    equivalence_margin: Mapping[str, Optional[float]]
    tuning: Optional[StoredTuning]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "StoredSpec":
        """The view of a stored spec's JSON."""
        envs = tuple(d["envs"])
        units = d.get("td_units", "scaled")
        return cls(kind=d.get("kind") or ENSEMBLES, description=d.get("description", ""), envs=envs,
                   members_source=d["members"]["source"], aggregations=tuple(d["aggregations"]),
                   modes=tuple(d["modes"]), runs=_per_env(d.get("runs", 1), envs), steps=_per_env(d["steps"], envs),
                   metric_window=int(d.get("metric_window", METRIC_WINDOW)),
                   td_units=(units,) if isinstance(units, str) else tuple(units),
                   factors=MappingProxyType({n: tuple(v) for n, v in (d.get("factors") or {}).items()}),
                   best_single=bool(d.get("best_single", False)),
                   equivalence_margin=_margins(d.get("equivalence_margin"), envs),
                   tuning=StoredTuning.from_dict(d["tuning"]) if d.get("tuning") else None)

    @classmethod
    def of(cls, study: _HasSpec) -> "StoredSpec":
        """The view of a stored study's spec (anything with a ``spec`` dict: a ``wqe_studies`` row)."""
        return cls.from_dict(study.spec)

    @property
    def is_tuning(self) -> bool:
        """Whether this is a tuning study (``kind = "tuning"``)."""
        return self.kind == TUNING

    @property
    def random_members(self) -> bool:
        """Whether the members are random ensembles drawn from a space (``members.source = "random"``)."""
        return self.members_source == RANDOM_SOURCE

    def factor_levels(self) -> dict[str, list[Any]]:
        """The study's factors with a ``td_units`` list among them (:func:`wqe.vocab.study_factors`)."""
        return study_factors(self.factors, self.td_units)

    def aggregation_labels(self) -> list[str]:
        """The aggregations of the study's cells: each strategy, then its factor levels' variants, e.g.
        ``STRATEGY@env`` after each weighted one when it runs both TD units (:func:`wqe.vocab.variants`)."""
        return [label for label, _, _ in variants(list(self.aggregations), self.factor_levels())]

    def mode_labels(self, mode: str) -> list[str]:
        """The aggregation labels with runs in ``mode`` (an online-only factor's levels: online only)."""
        return [label for label, _, _ in variants(list(self.aggregations), self.factor_levels(), mode)]

    @property
    def has_factors(self) -> bool:
        """Whether the study crosses run settings with its aggregations (labels beyond the strategies)."""
        return any(variant_suffix(a) for a in self.aggregation_labels())

    @property
    def has_env_td(self) -> bool:
        """Whether the study runs its weighted aggregations in both TD units."""
        return any(a.endswith(ENV_TD) for a in self.aggregation_labels())
