"""``platform study report``: a study's tables and figures as files a researcher pastes into a paper.

Tables are written as CSV (the export columns, docs/studies.md) and as Markdown; figures as SVG and PNG,
drawn with matplotlib's Agg backend (:mod:`wqe.figures`), which renders in-process with the fonts matplotlib
ships: no browser, display or network, so a report is made the same way on a fresh machine, a cluster node or
in CI. The study is loaded once (:func:`load_report`: its status and its records, :mod:`wqe.analysis.runs`);
every table is then computed from those records (:func:`wqe.analysis.exports.export_rows`) and every figure
drawn from them. This module formats and writes; it computes no statistic.

Figures (each file ``NAME.svg`` and ``NAME.png``):

- ``fig3-final-MODE``: final performance with 95% CIs per env, group and aggregation (paper Fig. 3); the
  best-single baseline as a band.
- ``fig4-curves-ENV-MODE``: learning curves, mean test return with 95% CI bands per aggregation, one panel
  per group (paper Fig. 4).
- ``fig5-weights-ENV-GROUP``: W per member and the fraction of test steps each member's action was chosen,
  for the first ensemble of the group under Softmax TDError (else the study's first weighted aggregation) in
  its first mode (paper Fig. 5); for random studies the first six ensembles only. ``...-env-td``: the same with
  TD errors in env units, for studies that run both units.
- ``paired-MODE``: Softmax TDError minus each other aggregation on matched units, mean and 95% CI per env.
- ``iqm-MODE``: IQM with its stratified-bootstrap 95% CI per aggregation, P(improvement over average) noted.
- ``tuning`` (tuning studies): best so far against environment steps per tuner, with the retrained picks
  and the ensembles at their cost.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Optional, Sequence
from urllib.parse import quote

from sqlalchemy.orm import Session

import wqe
from wqe import figures
from wqe.analysis.exports import Table, export_rows, write_csv
from wqe.analysis.runs import EnsembleRecord, StudyRecords, load_study
from wqe.analysis.tables import SUMMARY_TABLES, pair_unit
from wqe.store.models import Study
from wqe.study.status import StudyStatus, study_status
from wqe.vocab import BEST_SINGLE, TUNING_PREFIXES, WEIGHTED_STRATEGIES, describe_factors, strategy_of

#: Random-ensemble studies: Fig. 5 for this many of their ensembles.
WEIGHT_FIGURES_PER_ENV = 6
#: The full model of the paper, whose W traces Fig. 5 shows where a study runs it.
FULL_MODEL = "softmax_tderror"
Figures = list[tuple[str, list[Path]]]  # (caption, the figure's files)


def _num(v: Any) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        if abs(v) >= 1e7:
            return f"{v:.4e}"
        return f"{v:.1f}" if abs(v) >= 100 else f"{v:.4g}"
    return "" if v is None else str(v)


def md_text(s: str) -> str:
    """Text from a study (its name, description, group names) safe in a Markdown line: ``&``, ``<`` and ``>``
    as entities (no stored HTML reaches a renderer that allows HTML), line breaks as spaces (no new heading,
    list or table row), ``\\``, ``[`` and ``]`` escaped (no escape or link of its own)."""
    s = s.replace("\\", "\\\\").replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return re.sub(r"\s*[\r\n]+\s*", " ", s).replace("[", "\\[").replace("]", "\\]")


def md_cell(v: Any) -> str:
    """A Markdown table cell: a number formatted (:func:`_num`), text through :func:`md_text`, ``|`` escaped."""
    return md_text(_num(v)).replace("|", "\\|")


def markdown_table(columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> str:
    """Rows as a GitHub-flavoured Markdown table (numbers of 100 or more to one decimal, smaller ones to 4
    significant digits, missing ones empty; text cells escaped by :func:`md_cell`)."""
    lines = ["| " + " | ".join(map(md_cell, columns)) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(md_cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"



@dataclass(frozen=True)
class ReportInput:
    """Everything a report is made from, loaded once: the study's name and origin, its status and records."""

    name: str
    spec_name: str
    created_at: datetime
    status: StudyStatus
    data: StudyRecords


def load_report(session: Session, study: Study) -> ReportInput:
    """Load what the report of ``study`` is made from: its status and every run, point, ensemble and trial."""
    return ReportInput(study.name, study.spec_name, study.created_at, study_status(session, study),
                       load_study(session, study))


def write_report(session: Session, study: Study, out: Path) -> list[Path]:
    """Write the study's tables (CSV and Markdown) and figures (SVG and PNG) into ``out`` with an index
    ``README.md``; returns every file written."""
    return write_loaded_report(load_report(session, study), out)


def report_tables(data: StudyRecords) -> dict[str, Table]:
    """The tables a report holds: the summary tables, and those the study's design has (equivalence with a best
    single member, env-unit regret, pairs within groups, credit, tuning)."""
    spec, aggs = data.spec, data.spec.aggregation_labels()
    names = [n for n in SUMMARY_TABLES if n != "equivalence" or spec.best_single] + \
        (["regret_env", "regret_groups_env"] if spec.has_env_td else []) + \
        (["paired_groups"] if pair_unit(spec) == "run" else []) + \
        (["credit", "credit_curve"] if any(strategy_of(a) in WEIGHTED_STRATEGIES for a in aggs) else []) + \
        (["tuning", "trials"] if spec.is_tuning else []) + ["runs"]
    return {name: export_rows(data, name) for name in names}


def weight_ensembles(data: StudyRecords, env: str) -> list[EnsembleRecord]:
    """The ensembles of ``env`` that get a Fig. 5: the first of each group (the first few of a random study),
    not the baseline nor a tuning study's single members."""
    first: dict[str, EnsembleRecord] = {}
    for e in data.ensembles.values():  # in id order
        if e.env == env and e.group != BEST_SINGLE and not e.group.startswith(TUNING_PREFIXES):
            first.setdefault(e.group, e)
    return list(first.values())[:WEIGHT_FIGURES_PER_ENV if pair_unit(data.spec) == "ensemble" else None]


def report_figures(data: StudyRecords, tabs: dict[str, Table], fdir: Path) -> Figures:
    """Draw every figure of the report into ``fdir`` from the records and the computed tables."""
    modes, aggs = list(data.spec.modes), data.spec.aggregation_labels()
    figs: Figures = []
    for mode in modes:
        figs.append((f"Final performance, {mode} (Fig. 3)", figures.fig_final(tabs["final"][1], mode, aggs, fdir)))
    for env in data.spec.envs:
        for mode in modes:
            figs.append((f"Learning curves, {env}, {mode} (Fig. 4)", figures.fig_curves(data, env, mode, fdir)))
    # The full model (Softmax TDError) where the study has it, else its first weighted aggregation; with factors
    # (both TD units, W's learning rates), each of its variants too (same seeds): the W traces side by side.
    weighted: Optional[str] = FULL_MODEL if FULL_MODEL in aggs else next(
        (a for a in aggs if a in WEIGHTED_STRATEGIES), None)
    if weighted:
        for env in data.spec.envs:
            for e in weight_ensembles(data, env):
                for agg in [a for a in aggs if strategy_of(a) == weighted]:
                    figs.append((f"W and action choices, {env} {e.group}, {agg} {modes[0]} (Fig. 5)",
                                 figures.fig_weights(data, e, agg, modes[0], fdir)))
    for mode in modes:
        figs.append((f"Paired differences, {mode}", figures.fig_paired(tabs["paired"][1], mode, fdir)))
        figs.append((f"IQM, {mode}", figures.fig_iqm(tabs["robust"][1], mode, fdir)))
    if "tuning" in tabs:
        figs.append(("Tuning against the ensembles", figures.fig_tuning(tabs["tuning"][1], fdir)))
    return figs


def write_loaded_report(report: ReportInput, out: Path) -> list[Path]:
    """Write a loaded report's tables, figures and index into ``out``; returns every file written."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables").mkdir(exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    written: list[Path] = []
    tabs = report_tables(report.data)
    for name, (cols, rows) in tabs.items():
        with open(out / "tables" / f"{name}.csv", "w", newline="") as fh:
            write_csv(fh, cols, rows)
        written.append(out / "tables" / f"{name}.csv")
        if name not in CSV_ONLY:  # a row per run: a spreadsheet's, not a page's
            (out / "tables" / f"{name}.md").write_text(markdown_table(cols, rows))
            written.append(out / "tables" / f"{name}.md")
    figs = report_figures(report.data, tabs, out / "figures")
    for _, paths in figs:
        written += paths
    index = out / "README.md"
    index.write_text(index_text(report, tabs, figs))
    written.append(index)
    return written


CAPTIONS = {"regret": "Average relative regret (Eq. 11, Table 2), with each sum's bootstrap 95% CI and p_lowest, "
                      "its chance of the lowest regret when runs are resampled within cells",
            "final": "Final performance (95% CI)",
            "regret_env": "Average relative regret, weighted aggregations with TD errors in env units",
            "paired": "Paired differences (p_value: paired t-test; p_holm: Holm over the table's rows)",
            "paired_groups": "Paired differences within each group (p_holm: Holm over the table's rows)",
            "equivalence": "Each ensemble against the best single member: Welch difference, TOST at the margin "
                           "(equivalent: the 90% CI inside +-margin; else better or worse: the 95% CI excludes 0; else "
                           "inconclusive)",
            "robust": "IQM and probability of improvement",
            "regret_groups": "Regret per env and group (bootstrap 95% CI and p_lowest per cell)",
            "tuning": "Tuning curves and comparisons",
            "trials": "Tuning trials",
            "credit": "Where W puts the credit: final W and test-action shares of the good members and of the "
                      "smallest reward scale",
            "credit_curve": "The credit's W shares at every test, over training"}
#: The report's tables written as CSV only.
CSV_ONLY = ("runs",)
#: The tables the index shows inline, in this order (the others are linked).
INDEX_TABLES = ("regret", "regret_env", "final", "paired", "equivalence", "robust", "regret_groups", "credit", "tuning")


def index_text(report: ReportInput, tabs: dict[str, Table], figs: Figures) -> str:
    """The report's ``README.md``: the study's state, the main tables inline, every figure."""
    st, c = report.status, report.status.runs
    lines = [f"# Study {md_text(report.name)}", "", md_text(report.data.spec.description), "",
             f"Spec {md_text(report.spec_name)}; created {report.created_at:%Y-%m-%d %H:%M} UTC; wqe {wqe.__version__}; "
             f"{c['done']} of {c['total']} runs done, {c['failed']} failed"
             + (f", {c['pruned']} pruned" if c["pruned"] else "") + f"; {st.steps_done} of {st.steps_total} steps.",
             *(["", "Factors, crossed with the aggregations on common seeds: "
                f"{md_text(describe_factors(report.data.spec.factor_levels()))}."] if report.data.spec.has_factors
               else []),
             "", "Tables: `tables/NAME.csv` (columns in docs/studies.md) and `tables/NAME.md`. Figures: "
             "`figures/NAME.svg` and `.png` (matplotlib, Agg backend).", ""]
    for name in INDEX_TABLES:
        if name in tabs:
            lines += [f"## {CAPTIONS[name]}", "", markdown_table(*tabs[name]), ""]
    if "paired_groups" in tabs:
        lines += [f"{CAPTIONS['paired_groups']}: [tables/paired_groups.md](tables/paired_groups.md).", ""]
    if "credit_curve" in tabs:
        lines += [f"{CAPTIONS['credit_curve']}: [tables/credit_curve.md](tables/credit_curve.md).", ""]
    lines += ["Every run with its performance (recompute any pooled number from it): [tables/runs.csv](tables/runs.csv).",
              ""]
    if "trials" in tabs:
        lines += ["Trials with their hyperparameters: [tables/trials.csv](tables/trials.csv).", ""]
    lines += ["## Figures", ""]
    for caption, paths in figs:
        for p in paths:
            if p.suffix == ".png":
                lines += [f"### {md_text(caption)}", "", f"![{md_text(caption)}](figures/{quote(p.name)})", ""]
    return "\n".join(lines)
