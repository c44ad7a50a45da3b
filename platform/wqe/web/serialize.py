"""From the store's rows and the analysis results to the API's response models and CSV downloads.

Nothing here computes a statistic: the numbers come from :mod:`wqe.analysis` and :mod:`wqe.study.status`;
this module only renames fields and turns non-finite floats into null (JSON has no NaN).
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Optional

from fastapi.responses import StreamingResponse

from wqe.analysis.exports import csv_chunks
from wqe.analysis.stats import Estimate
from wqe.rl.config import MemberConfig
from wqe.store.models import Ensemble, Run, StudyEstimate
from wqe.study.status import StudyStatus
from wqe.web import schemas as S  # noqa: N812


def finite(x: Any) -> Optional[float]:
    """``x`` as a float if it is a finite number, else None (JSON null)."""
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def finite_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Table rows with their non-finite floats as None."""
    return [{c: (finite(v) if isinstance(v, float) else v) for c, v in row.items()} for row in rows]


def interval(est: Estimate) -> list[Optional[float]]:
    """An estimate's CI as ``[low, high]`` (null bounds where it has none)."""
    return [finite(est.ci_low), finite(est.ci_high)]


def summary(st: StudyStatus) -> S.StudySummary:
    """A study's status (the CLI's definition, :func:`wqe.study.status.study_status`) as the API shows it."""
    return S.StudySummary(name=st.name, spec=st.spec, description=st.description, created_at=st.created_at,
                          started_at=st.started_at, runs=S.Counts(**st.runs), steps_done=st.steps_done,
                          steps_total=st.steps_total, steps_per_second=finite(st.steps_per_second),
                          eta_seconds=finite(st.eta_seconds), kind=st.kind,
                          tuners=[S.TunerProgress(**vars(t)) for t in st.tuners])


def estimate_info(row: StudyEstimate | None) -> S.StudyEstimate | None:
    """A study's recorded estimate as the API shows it (None without one)."""
    if row is None:
        return None
    return S.StudyEstimate(cpu_hours=finite(row.cpu_hours) or 0.0, wall_seconds=finite(row.wall_seconds) or 0.0,
                           workers=row.workers, peak_memory_mb=finite(row.peak_memory_mb) or 0.0,
                           checkpoint_mb=finite(row.checkpoint_mb) or 0.0,
                           machine=f"{row.cpu_model} ({row.cpu_capability}), {row.device}", cpu_model=row.cpu_model,
                           cpu_capability=row.cpu_capability, device=row.device,
                           measured_at=row.measured_at.isoformat())


def cell_of(run: Run) -> dict[str, str]:
    """A run's cell fields, as the response models name them."""
    return {"env": run.env, "group": run.group_name, "aggregation": run.aggregation, "mode": run.mode}


def run_row(run: Run) -> S.RunRow:
    """A run as a row of the runs table."""
    return S.RunRow(id=run.id, **cell_of(run), seed=run.seed, status=run.status, progress_step=run.progress_step,
                    steps_total=run.steps_total, performance=finite(run.performance), error=run.error)


def member_infos(ens: Ensemble) -> list[S.MemberInfo]:
    """An ensemble's members, labelled by their hyperparameters."""
    out = []
    for m in ens.members:
        cfg = MemberConfig(**m.config)
        out.append(S.MemberInfo(position=m.position, label=cfg.label or cfg.short(), role=cfg.role,
                                algo=cfg.algo, config=m.config))
    return out


class CSVResponse(StreamingResponse):
    """A CSV download, streamed; its media type is what the OpenAPI document declares for the CSV endpoints."""

    media_type = "text/csv"


#: The OpenAPI description of a CSV endpoint's 200 response.
CSV_CONTENT: dict[int | str, dict[str, Any]] = {
    200: {"description": "CSV with a header row; non-finite numbers are empty cells",
          "content": {"text/csv": {"schema": {"type": "string"}}}}}


def csv_response(rows: Iterable[dict[str, Any]], columns: list[str], filename: str) -> CSVResponse:
    """Rows as a CSV attachment streamed in chunks as ``rows`` yields them (the CSV writer of the exports:
    non-finite numbers as empty cells, formula-like text neutralised)."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in filename)
    return CSVResponse(csv_chunks(columns, rows), headers={"Content-Disposition": f'attachment; filename="{safe}"'})
