"""The export tables: their registry and columns, each table loaded and computed, and CSV writing.

One place for what ``platform study export``, ``platform study report`` and the dashboard's downloads serve
(columns: docs/studies.md and the docstrings of :mod:`wqe.analysis.tables` and :mod:`wqe.analysis.tuning`).
:func:`export_rows` computes a table from a study's records (pure); :func:`export_table` first loads just
the records that table needs (:mod:`wqe.analysis.runs`).
"""

from __future__ import annotations

import csv
import io
import math
import re
from typing import IO, Any, Iterable, Iterator, Sequence

from sqlalchemy.orm import Session

from wqe.analysis import credit, tables, tuning
from wqe.analysis.runs import (DONE, RunQuery, StudyRecords, iter_episodes, iter_points, load_ensembles,
                               load_performances, load_runs, load_study, run_performances)
from wqe.analysis.regret import regret_stat_columns
from wqe.analysis.credit import CREDIT_COLUMNS, CREDIT_CURVE_COLUMNS
from wqe.analysis.tables import (CURVE_COLUMNS, RUN_TABLE_COLUMNS, EQUIVALENCE_COLUMNS, FINAL_COLUMNS, PAIRED_COLUMNS,
                                 PAIRED_GROUP_COLUMNS, ROBUST_COLUMNS, SUMMARY_TABLES, WEIGHT_COLUMNS,
                                 regret_aggregations)
from wqe.analysis.tuning import TRIAL_COLUMNS, TUNING_COLUMNS
from wqe.store.models import Study
from wqe.stored_spec import StoredSpec

EXPORTS = ("regret", "regret_groups", "regret_env", "regret_groups_env", "final", "paired", "paired_groups",
           "equivalence", "robust", "credit", "credit_curve", "runs", "curves", "weights", "tuning", "trials")
#: The tables computed from the done runs' performances alone (:func:`wqe.analysis.tables.summary_tables`).
PERFORMANCE_TABLES = ("final", "regret", "regret_groups", "regret_env", "regret_groups_env", "paired",
                      "paired_groups", "equivalence", "robust")
Table = tuple[list[str], list[dict[str, Any]]]
#: The tables of where W puts the credit (:mod:`wqe.analysis.credit`): the done runs' points and their members.
CREDIT_TABLES = ("credit", "credit_curve")
#: The long tables (a row per test point or episode, per member): streamed from the store in chunks.
STREAMED = ("curves", "weights")
#: A text cell starting with one of these is a formula to a spreadsheet (OWASP's list, with the full-width forms
#: that some spreadsheets fold to ASCII): it gets a leading single quote, so that it is shown as text.
FORMULA_STARTS = frozenset("=+-@\t\r\uff1d\uff0b\uff0d\uff20")
#: A plain decimal number: a text cell that is one (e.g. ``-3.5``) is no formula and stays as it is.
NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
#: Rows per chunk of CSV text when a CSV is streamed.
CSV_CHUNK_ROWS = 1000


def table_columns(spec: StoredSpec, table: str) -> list[str]:
    """The columns of one exportable table of a study (regret tables have one per aggregation, then each one's
    bootstrap interval and p_lowest)."""
    plain, env = regret_aggregations(spec), regret_aggregations(spec, True)
    plain, env = [*plain, *regret_stat_columns(plain)], [*env, *regret_stat_columns(env)]
    columns = {"tuning": TUNING_COLUMNS, "trials": TRIAL_COLUMNS, "final": FINAL_COLUMNS, "paired": PAIRED_COLUMNS,
               "paired_groups": PAIRED_GROUP_COLUMNS, "equivalence": EQUIVALENCE_COLUMNS, "credit": CREDIT_COLUMNS,
               "credit_curve": CREDIT_CURVE_COLUMNS, "runs": RUN_TABLE_COLUMNS, "robust": ROBUST_COLUMNS,
               "curves": CURVE_COLUMNS, "weights": WEIGHT_COLUMNS,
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
    if table == "runs":
        return columns, tables.run_rows(data)
    if table == "credit":
        return columns, credit.credit_table(data)
    if table == "credit_curve":
        return columns, credit.credit_curve_table(data)
    perfs = run_performances(data.runs, data.points, data.spec.metric_window)
    return columns, tables.summary_tables(data.spec, perfs, (table,))[table]


def load_for(session: Session, study: Study, table: str) -> StudyRecords:
    """The records one exportable table is computed from, and no more (the performance tables and credit: the
    done runs' points; a tuning table of another study: no points)."""
    table_columns(StoredSpec.of(study), table)  # an unknown table is a KeyError before any query
    if table in ("tuning", "trials"):
        spec = StoredSpec.of(study)
        return load_study(session, study, None if spec.is_tuning else (), ensembles=False)
    return load_study(session, study, DONE if table in (*PERFORMANCE_TABLES, *CREDIT_TABLES, "runs") else None,
                      ensembles=table in (*CREDIT_TABLES, "weights"), trials=False, episodes=table == "curves")


def export_table(session: Session, study: Study, table: str) -> Table:
    """Columns and rows of one exportable table (the CSV exports and the dashboard's downloads)."""
    return export_rows(load_for(session, study, table), table)


def streamed_rows(session: Session, study: Study, table: str, chunk: int = CSV_CHUNK_ROWS
                  ) -> Iterator[dict[str, Any]]:
    """The rows of a long table (``curves``, ``weights``), equal to :func:`export_table`'s and in its order,
    reading the points and episodes ``chunk`` rows at a time: memory stays one chunk, not the study."""
    every = RunQuery(study.id)
    runs = {r.id: r for r in load_runs(session, every)}  # small: one row per run
    meta = {i: tables.run_meta(r) for i, r in runs.items()}
    if table == "weights":
        algos = {e.id: tables.member_algos(e) for e in load_ensembles(session, study.id).values()}
        for tp in iter_points(session, every, chunk):
            if tp.run_id in runs:  # a run queued after the runs were read is not in the table, as in export_table
                yield from tables.weight_point_rows(meta[tp.run_id], algos.get(runs[tp.run_id].ensemble_id, []), tp)
    elif table == "curves":
        for tp in iter_points(session, every, chunk):
            if tp.run_id in meta:
                yield tables.curve_test_row(meta[tp.run_id], tp)
        for er in iter_episodes(session, every, chunk):
            if er.run_id in meta:
                yield tables.curve_train_row(meta[er.run_id], er)
    else:
        raise KeyError(f"table {table!r} is not streamed: choose one of {', '.join(STREAMED)}")


def study_tables(session: Session, study: Study,
                 names: Sequence[str] = SUMMARY_TABLES) -> dict[str, list[dict[str, Any]]]:
    """The named summary tables of a study (all of them by default), from its done runs' performances."""
    return tables.summary_tables(StoredSpec.of(study), load_performances(session, study), names)


def csv_cell(v: Any) -> Any:
    """One CSV cell: numbers as they are (non-finite ones empty), text that a spreadsheet would run as a
    formula prefixed with a single quote (the one place every CSV writer neutralises its cells)."""
    if v is None:
        return ""
    if isinstance(v, (bool, int)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else ""
    s = str(v)
    if s and s[0] in FORMULA_STARTS and not NUMBER.fullmatch(s):
        return "'" + s
    return s


def csv_chunks(columns: list[str], rows: Iterable[dict[str, Any]],
               chunk_rows: int = CSV_CHUNK_ROWS) -> Iterator[str]:
    """Rows as CSV text with a header, ``chunk_rows`` rows per chunk (a row's missing columns empty, extra keys
    ignored, every cell through :func:`csv_cell`)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")  # csv.DictWriter's default line ending, as before
    w.writerow([csv_cell(c) for c in columns])
    for n, r in enumerate(rows, 1):
        w.writerow([csv_cell(r.get(c)) for c in columns])
        if n % chunk_rows == 0:
            yield buf.getvalue()
            buf.seek(0)
            buf.truncate()
    yield buf.getvalue()


def write_csv(fh: IO[str], columns: list[str], rows: Iterable[dict[str, Any]]) -> None:
    """Rows as CSV with a header; non-finite numbers become empty cells, formula-like text is neutralised."""
    for chunk in csv_chunks(columns, rows):
        fh.write(chunk)
