"""The export tables: their registry and columns, each table loaded and computed, and CSV writing.

One place for what ``platform study export``, ``platform study report`` and the dashboard's downloads serve
(columns: docs/studies.md and the docstrings of :mod:`wqe.analysis.tables` and :mod:`wqe.analysis.tuning`).
:func:`export_rows` computes a table from a study's records (pure); :func:`export_table` first loads just
the records that table needs (:mod:`wqe.analysis.runs`).
"""

from __future__ import annotations

import csv
import math
from typing import IO, Any, Sequence

from sqlalchemy.orm import Session

from wqe.analysis import tables, tuning
from wqe.analysis.runs import DONE, StudyRecords, load_performances, load_study, run_performances
from wqe.analysis.tables import (CREDIT_COLUMNS, CURVE_COLUMNS, FINAL_COLUMNS, PAIRED_COLUMNS, PAIRED_GROUP_COLUMNS,
                                 ROBUST_COLUMNS, SUMMARY_TABLES, WEIGHT_COLUMNS, regret_aggregations)
from wqe.analysis.tuning import TRIAL_COLUMNS, TUNING_COLUMNS
from wqe.store.models import Study
from wqe.stored_spec import StoredSpec

EXPORTS = ("regret", "regret_groups", "regret_env", "regret_groups_env", "final", "paired", "paired_groups", "robust",
           "credit", "curves", "weights", "tuning", "trials")
#: The tables computed from the done runs' performances alone (:func:`wqe.analysis.tables.summary_tables`).
PERFORMANCE_TABLES = ("final", "regret", "regret_groups", "regret_env", "regret_groups_env", "paired",
                      "paired_groups", "robust")
Table = tuple[list[str], list[dict[str, Any]]]


def table_columns(spec: StoredSpec, table: str) -> list[str]:
    """The columns of one exportable table of a study (regret tables have one per aggregation)."""
    plain, env = regret_aggregations(spec), regret_aggregations(spec, True)
    columns = {"tuning": TUNING_COLUMNS, "trials": TRIAL_COLUMNS, "final": FINAL_COLUMNS, "paired": PAIRED_COLUMNS,
               "paired_groups": PAIRED_GROUP_COLUMNS, "credit": CREDIT_COLUMNS,
               "robust": ROBUST_COLUMNS, "curves": CURVE_COLUMNS, "weights": WEIGHT_COLUMNS,
               "regret": ["mode", *plain], "regret_groups": ["env", "group", "mode", *plain],
               "regret_env": ["mode", *env], "regret_groups_env": ["env", "group", "mode", *env]}
    if table not in columns:
        raise KeyError(f"unknown table {table!r}: choose one of {', '.join(EXPORTS)}")
    return list(columns[table])


def export_rows(data: StudyRecords, table: str) -> Table:
    """Columns and rows of one exportable table, computed from a study's records (``curves`` needs them loaded
    with their episodes)."""
    columns = table_columns(data.spec, table)
    if table == "tuning":
        return columns, tuning.tuning_table(data)
    if table == "trials":
        return tuning.trials_table(data)
    if table == "curves":
        return columns, list(tables.curve_rows(data))
    if table == "weights":
        return columns, list(tables.weight_rows(data))
    if table == "credit":
        return columns, tables.credit_table(data)
    perfs = run_performances(data.runs, data.points, data.spec.metric_window)
    return columns, tables.summary_tables(data.spec, perfs, (table,))[table]


def load_for(session: Session, study: Study, table: str) -> StudyRecords:
    """The records one exportable table is computed from, and no more (the performance tables and credit: the
    done runs' points; a tuning table of another study: no points)."""
    table_columns(StoredSpec.of(study), table)  # an unknown table is a KeyError before any query
    if table in ("tuning", "trials"):
        spec = StoredSpec.of(study)
        return load_study(session, study, None if spec.is_tuning else (), ensembles=False)
    return load_study(session, study, DONE if table in (*PERFORMANCE_TABLES, "credit") else None,
                      ensembles=table in ("credit", "weights"), trials=False, episodes=table == "curves")


def export_table(session: Session, study: Study, table: str) -> Table:
    """Columns and rows of one exportable table (the CSV exports and the dashboard's downloads)."""
    return export_rows(load_for(session, study, table), table)


def study_tables(session: Session, study: Study,
                 names: Sequence[str] = SUMMARY_TABLES) -> dict[str, list[dict[str, Any]]]:
    """The named summary tables of a study (all of them by default), from its done runs' performances."""
    return tables.summary_tables(StoredSpec.of(study), load_performances(session, study), names)


def write_csv(fh: IO[str], columns: list[str], rows: list[dict[str, Any]]) -> None:
    """Rows as CSV with a header; non-finite numbers become empty cells."""
    w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()})
