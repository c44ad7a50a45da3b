"""How the CLI shows a study: its status line, its failed runs, the live table while it trains."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import typer


def eta(seconds: float | None) -> str:
    """An ETA in minutes (or hours past 90 minutes); "-" when unknown."""
    if seconds is None:
        return "-"
    return f"{seconds / 60:.1f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def status_of(session_factory, study):  # noqa: ANN001, ANN201
    """The study's shared status (:func:`wqe.study.status.study_status`)."""
    from wqe.study.status import study_status

    with session_factory() as s:
        return study_status(s, study)


def status_dict(session_factory, study) -> dict[str, Any]:  # noqa: ANN001
    """``study status --json``: the shared status plus the stored overrides."""
    return {**asdict(status_of(session_factory, study)), "overrides": study.overrides}


def print_status(session_factory, study) -> None:  # noqa: ANN001
    """Print the study's progress line, its tuners and its first failed runs."""
    st = status_of(session_factory, study)
    c = st.runs
    typer.echo(f"{st.name}: {c['done']} done, {c['running']} running, {c['failed']} failed, "
               + (f"{c['pruned']} pruned, " if c["pruned"] else "")
               + f"{c['pending']} pending of {c['total']} runs; {st.steps_done}/{st.steps_total} steps"
               + (f"; ETA {eta(st.eta_seconds)}" if c["running"] else ""))
    for t in st.tuners:
        typer.echo(f"  tuner {t.tuner}: {t.finished}/{t.seeds} seeds finished; {t.queued}/{t.trials * t.seeds} "
                   f"trials queued, {t.complete} complete, {t.pruned} pruned, {t.failed} failed; "
                   f"{t.retrains} retrain runs")
    for f in st.failed[:10]:
        typer.echo(f"  failed run {f.run_id} ({f.env} {f.group} {f.aggregation} {f.mode} seed {f.seed}): {f.error}")


def live_table(session_factory, study, workers: int, where: str, pack: int):  # noqa: ANN001, ANN201
    """The live progress table of ``study run``."""
    from rich.table import Table

    st = status_of(session_factory, study)
    c = st.runs
    t = Table(title=f"study {study.name} ({workers} workers{where}, up to {pack} runs per pack)")
    for col in ("done", "running", "failed", "pending", "total", "steps/s", "ETA"):
        t.add_column(col, justify="right")
    t.add_row(str(c["done"]), str(c["running"]), str(c["failed"]), str(c["pending"]), str(c["total"]),
              f"{st.steps_per_second or 0:.0f}", eta(st.eta_seconds))
    return t
