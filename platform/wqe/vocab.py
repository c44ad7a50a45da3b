"""The platform's vocabularies as types, importable without torch (the dashboard and analysis use them).

- :data:`Strategy` / :data:`STRATEGIES`: the four aggregations of paper Section 3 (Eqs. 7-9).
- :data:`WEIGHTED_STRATEGIES`: those whose critic weights W are learned (Eq. 10).
- :data:`BEST_SINGLE`: the name of the single-member baseline in studies and tables.
- :data:`Mode`: the training modes of Section 3.2.
- :data:`PrecisionName`: a run's matrix-product precision, or ``auto`` (bf16 only where it pays).
- :class:`RunStatus`: a run's state in the job queue (the values stored in ``runs.status``).
- :data:`SINGLE`: the aggregation name of a tuning study's single-member runs (its trials and retrains).
- :data:`ENV_TD`, :func:`aggregation_labels`: the labels of weighted strategies run with env-unit TD errors.
- :data:`RANDOM_PREFIX`, :data:`TRIAL_PREFIX`, :data:`BEST_PREFIX`: group-name prefixes; :data:`TRIAL`,
  :data:`RETRAIN`: the roles of a tuning study's runs.
"""

from __future__ import annotations

import enum
from typing import Literal, get_args

Strategy = Literal["average", "softmax_average", "tderror", "softmax_tderror"]
STRATEGIES: tuple[str, ...] = get_args(Strategy)
WEIGHTED_STRATEGIES: tuple[str, ...] = ("tderror", "softmax_tderror")
BEST_SINGLE = "best_single"
SINGLE = "single"
#: In a study that runs the weighted strategies with TD errors in both units (``td_units = ["scaled", "env"]``),
#: the env-unit runs are labelled ``STRATEGY@env`` (their config says ``td_units = "env"``).
ENV_TD = "@env"
#: A run's aggregation in studies and tables: a strategy (or its env-TD variant), or a single member's runs.
Aggregation = Literal[Strategy, "tderror@env", "softmax_tderror@env", "best_single", "single"]
Mode = Literal["online", "alternate"]
MODES: tuple[str, ...] = get_args(Mode)
#: ``auto`` resolves to fp32 or bf16 when a run's pack starts, on the machine it starts on (``wqe.rl.precision``).
PrecisionName = Literal["fp32", "bf16", "auto"]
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


def aggregation_labels(strategies: list[str], td_units: str | list[str]) -> list[str]:
    """A study's aggregation labels: its strategies, and with ``td_units = ["scaled", "env"]`` (both) the
    weighted ones again as ``STRATEGY@env``, each right after its scaled twin."""
    units = [td_units] if isinstance(td_units, str) else list(td_units)
    out = []
    for a in strategies:
        out.append(a)
        if a in WEIGHTED_STRATEGIES and len(units) > 1:
            out.append(a + ENV_TD)
    return out


def strategy_of(label: str) -> str:
    """The strategy a run's aggregation label runs (``softmax_tderror@env`` -> ``softmax_tderror``)."""
    return label[: -len(ENV_TD)] if label.endswith(ENV_TD) else label


def check_strategy(strategy: str) -> str:
    """Return ``strategy`` if it is known, else raise ValueError naming the allowed ones."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown aggregation {strategy!r}: choose one of {', '.join(STRATEGIES)}")
    return strategy
