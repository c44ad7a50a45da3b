"""The HTML pages (studies list, a study, a run) and Plotly.js; the pages fill themselves from the JSON API."""

from __future__ import annotations

import functools
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response

from wqe.web.deps import RunDep, StudyDep, TemplatesDep

router = APIRouter(include_in_schema=False)


@functools.lru_cache(maxsize=1)
def plotly_js() -> Path:
    """plotly.min.js from the installed plotly package (no CDN)."""
    import plotly

    return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


@router.get("/", response_class=HTMLResponse)
def page_studies(request: Request, templates: TemplatesDep) -> HTMLResponse:
    """The studies list."""
    return templates.TemplateResponse(request, "studies.html", {})


@router.get("/studies/{name}", response_class=HTMLResponse)
def page_study(request: Request, study: StudyDep, templates: TemplatesDep) -> HTMLResponse:
    """One study's page (404 for an unknown study)."""
    return templates.TemplateResponse(request, "study.html", {"name": study.name})


@router.get("/runs/{run_id}", response_class=HTMLResponse)
def page_run(request: Request, run: RunDep, templates: TemplatesDep) -> HTMLResponse:
    """One run's page (404 for an unknown run)."""
    return templates.TemplateResponse(request, "run.html", {"run_id": run.id})


@router.get("/plotly.min.js")
def plotly() -> Response:
    """Plotly.js, served from the installed package so the dashboard needs no network."""
    return Response(plotly_js().read_bytes(), media_type="application/javascript",
                    headers={"Cache-Control": "max-age=86400"})
