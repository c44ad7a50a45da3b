"""The dashboard: a FastAPI app over the store (opened read-only) and the analysis tables.

JSON under ``/api`` with typed response models (OpenAPI at ``/docs``); three HTML pages that use it; Plotly.js
served from the installed plotly package, so nothing comes from a CDN. The routes live in
:mod:`wqe.web.routers` (studies, runs, pages), their shared lookups in :mod:`wqe.web.deps`, and every number
they serve comes from :mod:`wqe.analysis` and :mod:`wqe.study.status`.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from wqe.resources import shipped_folders
from wqe.store.engine import make_engine, sessions
from wqe.web.routers import pages, runs, studies


def web_dir() -> Path:
    """The dashboard's templates and static files: the repo's ``web/``, or the wheel's ``wqe.assets.web``."""
    for d in shipped_folders("web"):
        if (d / "templates").is_dir():
            return d
    raise RuntimeError("the dashboard's web/ folder is missing from this installation")


def create_app(db_url: str | None = None) -> FastAPI:
    """Build the app for one database, opened read-only."""
    wd = web_dir()
    app = FastAPI(title="wqe dashboard", version="1", description="Studies of Online Weighted Q-Ensembles.")
    app.state.session_factory = sessions(make_engine(db_url, read_only=True))
    app.state.templates = Jinja2Templates(directory=str(wd / "templates"))
    app.mount("/static", StaticFiles(directory=str(wd / "static")), name="static")
    for router in (studies.router, runs.router, pages.router):
        app.include_router(router)
    return app
