"""FastAPI dependencies of the dashboard: a database session from the app's state, a study or a run looked up
by its path parameter (a 404 when there is none), and the query parameters' vocabularies.

``create_app`` puts ``session_factory`` (a sessionmaker over the read-only engine) and ``templates`` on
``app.state``; the routers only ever reach them through these functions.
"""

from __future__ import annotations

from typing import Annotated, Any, Iterator

from fastapi import Depends, HTTPException, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.templating import Jinja2Templates
from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.store.models import Ensemble, Run, Study
from wqe.vocab import AGGREGATION_MAX, AGGREGATION_PATTERN
from wqe.web import schemas as S  # noqa: N812

#: Largest id or cursor a database integer column holds; larger values are a 422, not a driver overflow.
DB_INT = 2**63 - 1
#: Points a curve or trace is downsampled to by default.
MAX_POINTS = 400


#: The 404 a route documents when its path names a study, run, ensemble or table that does not exist. The
#: schema is spelled out with its media type because FastAPI would give a ``model=`` the route's own media type,
#: and a CSV route's 404 is JSON all the same.
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {
    "description": "no such study, run, ensemble or table",
    "content": {"application/json": {"schema": S.NotFound.model_json_schema()}}}}


#: The 503 a heavy route documents: too many heavy requests at once (see :class:`wqe.web.guard.HeavyGate`).
BUSY: dict[int | str, dict[str, Any]] = {503: {
    "description": "busy: too many heavy requests at once; retry after the Retry-After header's seconds",
    "content": {"application/json": {"schema": S.Busy.model_json_schema()}}}}


def heavy_slot(request: Request) -> Iterator[None]:
    """A slot of the app's :class:`wqe.web.guard.HeavyGate` for this request (a 503 when none is free)."""
    yield from request.app.state.heavy.hold()


#: The dependency of every heavy route.
HEAVY = [Depends(heavy_slot)]


def not_found(what: str) -> HTTPException:
    """A 404 whose body is :class:`wqe.web.schemas.NotFound`."""
    return HTTPException(404, what)


def refuse_nul(request: Request) -> None:
    """A 404 for a NUL character in a path parameter (no name holds one), a 422 for one in a query parameter:
    PostgreSQL refuses them in a query, which would be a 500."""
    if any("\x00" in str(v) for v in request.path_params.values()):
        raise not_found("no such name: it holds a NUL character")
    bad = next((k for k, v in request.query_params.multi_items() if "\x00" in k + v), None)
    if bad is not None:
        raise RequestValidationError([{"type": "value_error", "loc": ("query", bad.replace("\x00", "")),
                                       "msg": "a NUL character is not allowed", "input": None}])


def get_session(request: Request) -> Iterator[Session]:
    """One read-only session per request, from ``app.state.session_factory`` (after :func:`refuse_nul`)."""
    refuse_nul(request)
    with request.app.state.session_factory() as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


def get_study(name: Annotated[str, Path(description="the study's name")], session: SessionDep) -> Study:
    """The study called ``name``, or a 404."""
    study = session.scalar(select(Study).where(Study.name == name))
    if study is None:
        raise not_found(f"no study {name!r}")
    return study


StudyDep = Annotated[Study, Depends(get_study)]


def get_run(run_id: Annotated[int, Path(ge=0, le=DB_INT, description="the run's id")], session: SessionDep) -> Run:
    """The run with id ``run_id``, or a 404."""
    run = session.get(Run, run_id)
    if run is None:
        raise not_found(f"no run {run_id}")
    return run


RunDep = Annotated[Run, Depends(get_run)]


def ensemble_of(session: Session, study: Study, ensemble_id: int) -> Ensemble:
    """The ensemble ``ensemble_id`` of ``study``, or a 404 (also when it belongs to another study).

    Called in the route, not as a dependency: FastAPI runs dependencies before it validates the route's own
    query parameters, and a bad aggregation or mode should be a 422 whatever the ensemble.
    """
    ens = session.get(Ensemble, ensemble_id)
    if ens is None or ens.study_id != study.id:
        raise not_found(f"no ensemble {ensemble_id} in study {study.name!r}")
    return ens


#: An aggregation label of a study's cells (a strategy, ``best_single``, or a factor level's ``STRATEGY@NAME=VALUE``).
AggregationLabel = Annotated[str, Query(max_length=AGGREGATION_MAX, pattern=AGGREGATION_PATTERN,
                                        description="an aggregation label of the study (its detail's aggregations, "
                                                    "or best_single)")]
MaxPoints = Annotated[int, Query(ge=2, le=5000, description="downsample to at most this many points")]


def get_templates(request: Request) -> Jinja2Templates:
    """The page templates, from ``app.state.templates``."""
    return request.app.state.templates


TemplatesDep = Annotated[Jinja2Templates, Depends(get_templates)]
