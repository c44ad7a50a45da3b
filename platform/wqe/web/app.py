"""The dashboard: a FastAPI app over the store (opened read-only) and the analysis tables.

JSON under ``/api`` with typed response models (the OpenAPI document at ``/openapi.json``; no ``/docs`` or
``/redoc``, whose pages load their scripts from a CDN); three HTML pages that use it; Plotly.js served from the
installed plotly package, so nothing comes from a CDN. :mod:`wqe.web.guard` checks the Host, adds the security
headers and bounds the heavy requests. The routes live in
:mod:`wqe.web.routers` (studies, runs, pages), their shared lookups in :mod:`wqe.web.deps`, and every number
they serve comes from :mod:`wqe.analysis` and :mod:`wqe.study.status`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from wqe.resources import shipped_folders
from wqe.store.engine import make_engine, sessions
from wqe.web.guard import HEAVY_LIMIT, Guard, HeavyGate, VersionCache
from wqe.web.routers import pages, runs, studies


def web_dir() -> Path:
    """The dashboard's templates and static files: the repo's ``web/``, or the wheel's ``wqe.assets.web``."""
    for d in shipped_folders("web"):
        if (d / "templates").is_dir():
            return d
    raise RuntimeError("the dashboard's web/ folder is missing from this installation")


def create_app(db_url: str | None = None, allowed_hosts: Iterable[str] = (), heavy_limit: int = HEAVY_LIMIT
               ) -> FastAPI:
    """Build the app for one database, opened read-only, answering the loopback names and ``allowed_hosts``,
    serving at most ``heavy_limit`` heavy requests at once."""
    wd = web_dir()
    app = FastAPI(title="wqe dashboard", version="1", description="Studies of Online Weighted Q-Ensembles.",
                  docs_url=None, redoc_url=None)  # their pages load scripts and fonts from a CDN
    app.add_middleware(Guard, allowed_hosts=tuple(allowed_hosts))
    app.state.heavy = HeavyGate(heavy_limit)
    app.state.tables_cache = VersionCache()
    app.state.session_factory = sessions(make_engine(db_url, read_only=True))
    app.state.templates = Jinja2Templates(directory=str(wd / "templates"))
    app.mount("/static", StaticFiles(directory=str(wd / "static")), name="static")
    for router in (studies.router, runs.router, pages.router):
        app.include_router(router)
    return app
