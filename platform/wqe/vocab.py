"""The platform's vocabularies as types, importable without torch (the dashboard and analysis use them).

- :data:`Strategy` / :data:`STRATEGIES`: the four aggregations of paper Section 3 (Eqs. 7-9).
- :data:`WEIGHTED_STRATEGIES`: those whose critic weights W are learned (Eq. 10).
- :data:`BEST_SINGLE`: the name of the single-member baseline in studies and tables.
- :data:`Mode`: the training modes of Section 3.2.
- :data:`PrecisionName`: a run's matrix-product precision, or ``auto`` (bf16 only where it pays).
- :class:`RunStatus`: a run's state in the job queue (the values stored in ``runs.status``).
- :data:`SINGLE`: the aggregation name of a tuning study's single-member runs (its trials and retrains).
- :data:`FACTORS`, :data:`W_FACTORS`, :func:`variants`, :func:`aggregation_labels`, :func:`strategy_of`: a study's
  ``[factors]`` (run settings crossed with the aggregations) and the labels of their levels (``@NAME=VALUE``;
  :data:`ENV_TD` for TD errors in env units).
- :data:`RANDOM_PREFIX`, :data:`TRIAL_PREFIX`, :data:`BEST_PREFIX`: group-name prefixes; :data:`TRIAL`,
  :data:`RETRAIN`: the roles of a tuning study's runs.
"""

from __future__ import annotations

import enum
import itertools
from typing import Any, Literal, Mapping, Sequence, get_args

Strategy = Literal["average", "softmax_average", "tderror", "softmax_tderror"]
STRATEGIES: tuple[str, ...] = get_args(Strategy)
WEIGHTED_STRATEGIES: tuple[str, ...] = ("tderror", "softmax_tderror")
BEST_SINGLE = "best_single"
SINGLE = "single"
#: In a study that runs the weighted strategies with TD errors in both units (``td_units = ["scaled", "env"]``),
#: the env-unit runs are labelled ``STRATEGY@env`` (their config says ``td_units = "env"``).
ENV_TD = "@env"
Mode = Literal["online", "alternate"]
MODES: tuple[str, ...] = get_args(Mode)
#: ``auto`` resolves to fp32 or bf16 when a run's pack starts, on the machine it starts on (``wqe.rl.precision``).
PrecisionName = Literal["fp32", "bf16", "auto"]
#: The paper's preset groups in its order (Table 2, Figs. 3-4): figures and tables list groups in this order, then
#: any others by name (:func:`group_order`).
PAPER_GROUPS: tuple[str, ...] = ("3good", "1good1bad", "1good3bad", "1good7bad")
#: Group names: a random study's drawn ensembles are ``random-K``; a tuning study's trials are in group
#: ``tune-TUNER`` and the retrains of each stream's pick in ``best-TUNER``.
RANDOM_PREFIX = "random-"
#: The group of the final table's rows that pool every random ensemble of an env (the paper's Swimmer numbers).
RANDOM_POOL = "random"
TRIAL_PREFIX, BEST_PREFIX = "tune-", "best-"
TUNING_PREFIXES: tuple[str, ...] = (TRIAL_PREFIX, BEST_PREFIX)
#: A tuning run's role (``tuning_runs.role``): a trial Optuna asked for, or a retrain of a stream's best trial.
TRIAL, RETRAIN = "trial", "retrain"


class RunStatus(str, enum.Enum):
    """A run's state in the queue: pending -> running -> done | failed | pruned (running -> pending when
    released). Only a tuning trial is pruned: its tuner's pruner stopped it early (docs/studies.md)."""

    pending = "pending"
    running = "running"
    done = "done"
    failed = "failed"
    pruned = "pruned"

    def __str__(self) -> str:
        return self.value


#: The run settings a spec's ``[factors]`` table may cross with its aggregations: the per-run settings that runs
#: of one lockstep pack may differ in (:data:`wqe.rl.config.PER_RUN_FIELDS`), so a factor's levels train together.
FACTORS: tuple[str, ...] = ("weight_lr", "member_epsilon", "td_units")
#: The factors only the weighted strategies use (W's learning rate, Eq. 10, and the units of its TD errors):
#: average and softmax_average run once, at their first level, not once per level with identical results.
W_FACTORS: tuple[str, ...] = ("weight_lr", "td_units")
#: The factor only online runs use (the chance of acting with a random member's action): alternate runs once.
ONLINE_FACTORS: tuple[str, ...] = ("member_epsilon",)
#: The longest aggregation label a run may have (``runs.aggregation``), and the shape of every label (a strategy or
#: a single member's runs, then factor levels), for checking one that arrives from outside (a web query).
AGGREGATION_MAX = 200
AGGREGATION_PATTERN = (r"^(average|softmax_average|tderror|softmax_tderror|best_single|single)"
                       r"(@[a-z_]+(=[0-9A-Za-z.+-]+)?)*$")
FACTOR_MARK = "@"


def group_order(groups: Sequence[str]) -> list[str]:
    """``groups`` once each in the paper's order (:data:`PAPER_GROUPS`), then the others by name."""
    return sorted(set(groups), key=lambda g: (PAPER_GROUPS.index(g) if g in PAPER_GROUPS else len(PAPER_GROUPS), g))


def level_text(value: Any) -> str:
    """A factor level as its label writes it: a number in the shortest form that reads back exactly (``0.001``,
    ``1e-05``: Python's repr), else as is."""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def level_suffix(name: str, value: Any) -> str:
    """The label suffix of one factor level that is not the factor's first: ``@weight_lr=0.001``; TD errors in env
    units keep their short ``@env`` (:data:`ENV_TD`)."""
    if name == "td_units" and value == "env":
        return ENV_TD
    return f"{FACTOR_MARK}{name}={level_text(value)}"


def study_factors(factors: Mapping[str, Sequence[Any]], td_units: str | Sequence[str]) -> dict[str, list[Any]]:
    """A spec's factors, name -> levels (first level first), with ``td_units = ["scaled", "env"]`` (the older
    spelling of a td_units factor) among them; td_units always last, so its ``@env`` ends a label."""
    out = {n: list(levels) for n, levels in factors.items() if n != "td_units"}
    units = factors.get("td_units") or ([td_units] if isinstance(td_units, str) else list(td_units))
    if len(units) > 1 or "td_units" in factors:
        out["td_units"] = list(units)
    return out


def variants(strategies: Sequence[str], factors: Mapping[str, Sequence[Any]],
             mode: str | None = None) -> list[tuple[str, str, dict[str, Any]]]:
    """Every cell variant of a study: (label, strategy, the factor settings), strategy by strategy in the spec's
    order, then the factors' levels crossed in their order (the first factor outermost). A label is the strategy
    followed by the suffix of each level that is not its factor's first (:func:`level_suffix`): the first levels
    are the study's baseline and unlabelled, so a study without factors has the paper's labels. A strategy crosses
    only the factors it uses (:data:`W_FACTORS`); with ``mode``, alternate runs cross no :data:`ONLINE_FACTORS`."""
    names = list(factors)
    out: list[tuple[str, str, dict[str, Any]]] = []
    for strategy in strategies:
        used = [n for n in names if (strategy in WEIGHTED_STRATEGIES or n not in W_FACTORS)
                and (mode in (None, "online") or n not in ONLINE_FACTORS)]
        for combo in itertools.product(*(factors[n] for n in used)):
            settings = {n: factors[n][0] for n in names}
            settings.update(zip(used, combo))
            label = strategy + "".join(level_suffix(n, v) for n, v in zip(used, combo) if v != factors[n][0])
            out.append((label, strategy, settings))
    return out


def aggregation_labels(strategies: list[str], td_units: str | list[str],
                       factors: Mapping[str, Sequence[Any]] | None = None) -> list[str]:
    """A study's aggregation labels (:func:`variants`, over every mode): its strategies, and with factors (or
    ``td_units = ["scaled", "env"]``) each weighted one again per level, e.g. ``STRATEGY@env`` right after its
    scaled twin."""
    return [label for label, _, _ in variants(strategies, study_factors(factors or {}, td_units))]


def describe_factors(factors: Mapping[str, Sequence[Any]]) -> str:
    """One line naming each factor's levels and their labels, e.g. ``weight_lr: 0.0001 (baseline, unlabelled),
    0.001 (@weight_lr=0.001)``; empty without factors."""
    parts = []
    for name, levels in factors.items():
        shown = [f"{level_text(levels[0])} (baseline, unlabelled)"]
        shown += [f"{level_text(v)} ({level_suffix(name, v)})" for v in levels[1:]]
        only = " (weighted aggregations only)" if name in W_FACTORS else " (online runs only)" \
            if name in ONLINE_FACTORS else ""
        parts.append(f"{name}{only}: {', '.join(shown)}")
    return "; ".join(parts)


def strategy_of(label: str) -> str:
    """The strategy a run's aggregation label runs (``softmax_tderror@weight_lr=0.001@env`` -> ``softmax_tderror``)."""
    return label.split(FACTOR_MARK, 1)[0]


def variant_suffix(label: str) -> str:
    """The factor levels of a label (``softmax_tderror@env`` -> ``@env``; a strategy alone -> empty)."""
    return label[len(strategy_of(label)):]


def check_strategy(strategy: str) -> str:
    """Return ``strategy`` if it is known, else raise ValueError naming the allowed ones."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown aggregation {strategy!r}: choose one of {', '.join(STRATEGIES)}")
    return strategy
