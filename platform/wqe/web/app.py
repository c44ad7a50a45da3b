"""The dashboard: a FastAPI app over the store (opened read-only) and the analysis tables.

JSON under ``/api`` with typed response models (OpenAPI at ``/docs``); three HTML pages that use it; Plotly.js
served from the installed plotly package, so nothing comes from a CDN.
"""

from __future__ import annotations

import io
import math
import sys
from collections import defaultdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Optional

from fastapi import Depends, FastAPI, HTTPException, Path as PathParam, Query, Request
from fastapi.responses import HTMLResponse, PlainTextResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from wqe.analysis import tables as T  # noqa: N812
from wqe.analysis.stats import mean_ci, paired_difference
from wqe.rl.config import MemberConfig
from wqe.store.engine import make_engine, sessions
from wqe.store.models import Ensemble, EpisodeReturn, Run, Study, TestPoint
from wqe.study import queue
from wqe.web import schemas as S  # noqa: N812

MAX_POINTS = 400
#: Largest id or cursor a database integer column holds; larger values are a 422, not a driver overflow.
DB_INT = 2**63 - 1
RunId = PathParam(..., ge=0, le=DB_INT)


def web_dir() -> Path:
    """The dashboard's templates and static files: the repo's ``web/`` or the installed copy."""
    here = Path(__file__).resolve()
    for d in (here.parents[3] / "web", Path(sys.prefix) / "share" / "wqe" / "web"):
        if (d / "templates").is_dir():
            return d
    raise RuntimeError("the dashboard's web/ folder is missing from this installation")


def plotly_js() -> Path:
    """plotly.min.js from the installed plotly package (no CDN)."""
    import plotly

    return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


def _f(x: Any) -> Optional[float]:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else None


def downsample(n: int, max_points: int) -> list[int]:
    """Evenly spaced indices into n points, at most ``max_points``, always keeping the first and last."""
    if n <= max_points:
        return list(range(n))
    step = (n - 1) / (max_points - 1)
    return sorted({round(i * step) for i in range(max_points)})


def cell_of(run: Run) -> dict[str, str]:
    """A run's cell fields, as the response models name them."""
    return {"env": run.env, "group": run.group_name, "aggregation": run.aggregation, "mode": run.mode}


def run_row(run: Run) -> S.RunRow:
    """A run as a row of the runs table."""
    return S.RunRow(id=run.id, **cell_of(run), seed=run.seed, status=run.status, progress_step=run.progress_step,
                    steps_total=run.steps_total, performance=_f(run.performance), error=run.error)


def points_by_index(pts: dict[int, list[TestPoint]], max_points: int) -> tuple[dict[int, list[TestPoint]], list[int]]:
    """The runs' test points grouped by test index, and the downsampled indices to show."""
    by_idx: dict[int, list[TestPoint]] = defaultdict(list)
    for plist in pts.values():
        for tp in plist:
            by_idx[tp.idx].append(tp)
    idxs = sorted(by_idx)
    return by_idx, [idxs[i] for i in downsample(len(idxs), max_points)]


def csv_response(rows: list[dict[str, Any]], columns: list[str], filename: str) -> Response:
    """Rows as a CSV attachment (non-finite numbers as empty cells)."""
    buf = io.StringIO()
    T.write_csv(buf, columns, rows)
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in filename)
    return Response(buf.getvalue(), media_type="text/csv", headers={"Content-Disposition": f'attachment; filename="{safe}"'})


def create_app(db_url: str | None = None) -> FastAPI:
    """Build the app for one database, opened read-only."""
    engine = make_engine(db_url, read_only=True)
    Session_ = sessions(engine)  # noqa: N806
    wd = web_dir()
    templates = Jinja2Templates(directory=str(wd / "templates"))
    app = FastAPI(title="wqe dashboard", version="1", description="Studies of Online Weighted Q-Ensembles.")
    app.mount("/static", StaticFiles(directory=str(wd / "static")), name="static")

    def db() -> Iterator[Session]:
        with Session_() as s:
            yield s

    def study_or_404(s: Session, name: str) -> Study:
        st = s.scalar(select(Study).where(Study.name == name))
        if st is None:
            raise HTTPException(404, f"no study {name!r}")
        return st

    def summary(s: Session, st: Study) -> S.StudySummary:
        p = queue.progress(s, st.id)
        eta = None
        if p["started_at"] and p["steps_done"] > 0 and p["runs"]["pending"] + p["runs"]["running"] > 0:
            started = datetime.fromisoformat(p["started_at"])
            if started.tzinfo is None:
                started = started.replace(tzinfo=timezone.utc)
            elapsed = (datetime.now(timezone.utc) - started).total_seconds()
            if elapsed > 0:
                eta = (p["steps_total"] - p["steps_done"]) / (p["steps_done"] / elapsed)
        return S.StudySummary(name=st.name, spec=st.spec_name, description=st.spec.get("description", ""),
                              created_at=st.created_at.isoformat(), started_at=p["started_at"],
                              runs=S.Counts(**p["runs"]), steps_done=p["steps_done"], steps_total=p["steps_total"],
                              eta_seconds=eta)

    def member_infos(ens: Ensemble) -> list[S.MemberInfo]:
        out = []
        for m in ens.members:
            cfg = MemberConfig(**m.config)
            out.append(S.MemberInfo(position=m.position, label=cfg.label or cfg.short(), role=cfg.role,
                                    config=m.config))
        return out

    # ------------------------------------------------------------------------------------------------ API
    @app.get("/api/studies", response_model=list[S.StudySummary], tags=["studies"])
    def list_studies(s: Session = Depends(db)) -> list[S.StudySummary]:
        """Every study with its progress."""
        return [summary(s, st) for st in s.scalars(select(Study).order_by(Study.id))]

    @app.get("/api/studies/{name}", response_model=S.StudyDetail, tags=["studies"])
    def get_study(name: str, s: Session = Depends(db)) -> S.StudyDetail:
        """A study: spec, axes, ensembles, failed runs."""
        st = study_or_404(s, name)
        ens = s.scalars(select(Ensemble).where(Ensemble.study_id == st.id).order_by(Ensemble.id)).all()
        failed = [S.FailedRun(run_id=r.id, **cell_of(r), seed=r.seed, error=r.error)
                  for r in s.scalars(select(Run).where(Run.study_id == st.id, Run.status == "failed"))]
        return S.StudyDetail(summary=summary(s, st), spec=st.spec, overrides=st.overrides or {},
                             envs=list(st.spec["envs"]), groups=list(dict.fromkeys(e.group_name for e in ens)),
                             aggregations=list(st.spec["aggregations"]), modes=list(st.spec["modes"]),
                             ensembles=[S.EnsembleInfo(id=e.id, env=e.env, group=e.group_name,
                                                       members=member_infos(e)) for e in ens],
                             failed=failed)

    @app.get("/api/studies/{name}/version", response_model=S.StudyVersion, tags=["studies"])
    def study_version(name: str, s: Session = Depends(db)) -> S.StudyVersion:
        """Poll this cursor; refetch the study's aggregates only when it changes."""
        st = study_or_404(s, name)
        progress = s.scalar(select(func.coalesce(func.sum(Run.progress_step), 0)).where(Run.study_id == st.id))
        states = ",".join(f"{k}{v}" for k, v in sorted(queue.counts(s, st.id).items()))
        points = s.scalar(select(func.count()).select_from(TestPoint).join(Run, Run.id == TestPoint.run_id)
                          .where(Run.study_id == st.id))
        return S.StudyVersion(version=f"{states};{progress};{points}")

    @app.get("/api/studies/{name}/tables", response_model=S.Tables, tags=["analysis"])
    def get_tables(name: str, s: Session = Depends(db)) -> S.Tables:
        """final, regret, paired and robust tables (non-finite numbers are null)."""
        st = study_or_404(s, name)
        tabs = T.study_tables(s, st)
        clean = {k: [{c: (_f(v) if isinstance(v, float) else v) for c, v in row.items()} for row in rows]
                 for k, rows in tabs.items()}
        return S.Tables(**clean)

    @app.get("/api/studies/{name}/tables/{table}.csv", response_class=PlainTextResponse, tags=["analysis"])
    def table_csv(name: str, table: str, s: Session = Depends(db)) -> Response:
        """One analysis table as a CSV download (final, regret, paired, robust, curves, weights)."""
        st = study_or_404(s, name)
        try:
            cols, rows = T.export_table(s, st, table)
        except KeyError:
            raise HTTPException(404, f"no table {table!r}") from None
        return csv_response(rows, cols, f"{st.name}-{table}.csv")

    def cell_runs(s: Session, st: Study, env: str, group: str, aggregation: str, mode: str) -> list[Run]:
        return s.scalars(select(Run).where(Run.study_id == st.id, Run.env == env, Run.group_name == group,
                                           Run.aggregation == aggregation, Run.mode == mode,
                                           Run.status.in_(("done", "running"))).order_by(Run.id)).all()

    def test_points(s: Session, run_ids: list[int]) -> dict[int, list[TestPoint]]:
        pts: dict[int, list[TestPoint]] = defaultdict(list)
        for tp in s.scalars(select(TestPoint).where(TestPoint.run_id.in_(run_ids)).order_by(TestPoint.run_id,
                                                                                             TestPoint.idx)):
            pts[tp.run_id].append(tp)
        return pts

    @app.get("/api/studies/{name}/curves", response_model=list[S.CellCurve], tags=["analysis"])
    def curves(name: str, env: Optional[str] = None, group: Optional[str] = None,
               aggregation: Optional[str] = None, mode: Optional[str] = None,
               max_points: int = Query(MAX_POINTS, ge=2, le=5000), s: Session = Depends(db)) -> list[S.CellCurve]:
        """Mean test return and 95% CI per test point over each matching cell's runs (Fig. 4)."""
        st = study_or_404(s, name)
        q = select(Run.env, Run.group_name, Run.aggregation, Run.mode).where(Run.study_id == st.id).distinct()
        for col, val in ((Run.env, env), (Run.group_name, group), (Run.aggregation, aggregation), (Run.mode, mode)):
            if val is not None:
                q = q.where(col == val)
        out = []
        for e, g, a, m in sorted(s.execute(q).all()):
            pts = test_points(s, [r.id for r in cell_runs(s, st, e, g, a, m)])
            by_idx, keep = points_by_index(pts, max_points)
            ests = [mean_ci([tp.ret for tp in by_idx[i]]) for i in keep]
            out.append(S.CellCurve(env=e, group=g, aggregation=a, mode=m, runs=len(pts),
                                   step=[by_idx[i][0].step for i in keep],
                                   mean=[_f(x.mean) for x in ests], ci_low=[_f(x.ci_low) for x in ests],
                                   ci_high=[_f(x.ci_high) for x in ests]))
        return out

    @app.get("/api/studies/{name}/weights", response_model=S.WeightTrace, tags=["analysis"])
    def weights(name: str, aggregation: str, mode: str, ensemble_id: int = Query(..., ge=0, le=DB_INT),
                max_points: int = Query(MAX_POINTS, ge=2, le=5000), s: Session = Depends(db)) -> S.WeightTrace:
        """Mean W and action-choice fractions per member over training for one ensemble (Fig. 5)."""
        st = study_or_404(s, name)
        ens = s.get(Ensemble, ensemble_id)
        if ens is None or ens.study_id != st.id:
            raise HTTPException(404, f"no ensemble {ensemble_id} in study {name!r}")
        runs = s.scalars(select(Run).where(Run.ensemble_id == ens.id, Run.aggregation == aggregation,
                                           Run.mode == mode, Run.status.in_(("done", "running")))).all()
        pts = test_points(s, [r.id for r in runs])
        n = len(ens.members)
        by_idx, keep = points_by_index(pts, max_points)
        w = [[None] * len(keep) for _ in range(n)]
        c = [[None] * len(keep) for _ in range(n)]
        for j, i in enumerate(keep):
            group = by_idx[i]
            for k in range(n):
                ws = [tp.weights[k] for tp in group if tp.weights[k] is not None]
                fr = [tp.choices[k] / max(sum(tp.choices), 1) for tp in group]
                w[k][j] = _f(sum(ws) / len(ws)) if ws else None
                c[k][j] = _f(sum(fr) / len(fr)) if fr else None
        return S.WeightTrace(ensemble_id=ens.id, env=ens.env, group=ens.group_name, aggregation=aggregation, mode=mode,
                             runs=len(pts), step=[by_idx[i][0].step for i in keep], members=member_infos(ens),
                             weights=w, choice_fraction=c)

    @app.get("/api/studies/{name}/pairs", response_model=S.Pairs, tags=["analysis"])
    def pairs(name: str, a: str, b: str, env: str, mode: str, s: Session = Depends(db)) -> S.Pairs:
        """Per-ensemble mean performance under aggregations a and b, matched by ensemble."""
        st = study_or_404(s, name)
        perfs = [p for p in T.run_performances(s, st) if p.env == env and p.mode == mode]
        by: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for p in perfs:
            by[p.aggregation][p.group].append(p.performance)
        groups = sorted(set(by[a]) & set(by[b]))
        pa = [sum(by[a][g]) / len(by[a][g]) for g in groups]
        pb = [sum(by[b][g]) / len(by[b][g]) for g in groups]
        ea, eb = mean_ci(pa), mean_ci(pb)
        ed = paired_difference(pa, pb) if groups else mean_ci([])
        return S.Pairs(env=env, mode=mode, a=a, b=b,
                       points=[S.PairPoint(group=g, a=x, b=y) for g, x, y in zip(groups, pa, pb)
                               if math.isfinite(x) and math.isfinite(y)],
                       mean_a=_f(ea.mean), ci_a=[_f(ea.ci_low), _f(ea.ci_high)], mean_b=_f(eb.mean),
                       ci_b=[_f(eb.ci_low), _f(eb.ci_high)], mean_diff=_f(ed.mean),
                       ci_diff=[_f(ed.ci_low), _f(ed.ci_high)])

    def run_or_404(s: Session, run_id: int) -> Run:
        run = s.get(Run, run_id)
        if run is None:
            raise HTTPException(404, f"no run {run_id}")
        return run

    @app.get("/api/runs/{run_id}", response_model=S.RunInfo, tags=["runs"])
    def get_run(run_id: int = RunId, s: Session = Depends(db)) -> S.RunInfo:
        """One run: cell, state, members, error."""
        r = run_or_404(s, run_id)
        return S.RunInfo(**run_row(r).model_dump(), study=s.get(Study, r.study_id).name, attempts=r.attempts,
                         worker=r.worker, config=r.config, members=member_infos(s.get(Ensemble, r.ensemble_id)))

    @app.get("/api/runs/{run_id}/points", response_model=S.RunPoints, tags=["runs"])
    def run_points(run_id: int = RunId, after_test: int = Query(-1, ge=-1, le=DB_INT),
                   after_episode: int = Query(0, ge=0, le=DB_INT),
                   s: Session = Depends(db)) -> S.RunPoints:
        """Test points with idx > after_test and episodes > after_episode: poll with the returned cursors."""
        r = run_or_404(s, run_id)
        tps = s.scalars(select(TestPoint).where(TestPoint.run_id == run_id, TestPoint.idx > after_test)
                        .order_by(TestPoint.idx)).all()
        eps = s.scalars(select(EpisodeReturn).where(EpisodeReturn.run_id == run_id,
                                                    EpisodeReturn.episode > after_episode)
                        .order_by(EpisodeReturn.episode)).all()
        return S.RunPoints(status=r.status, progress_step=r.progress_step,
                           tests=[S.TestPointOut(idx=t.idx, step=t.step, episode=t.episode, ret=t.ret,
                                                 weights=t.weights, choices=t.choices, mean_abs_td=t.mean_abs_td)
                                  for t in tps],
                           episodes=[S.EpisodeOut(episode=e.episode, step=e.step, ret=e.ret) for e in eps],
                           next_test=tps[-1].idx if tps else after_test,
                           next_episode=eps[-1].episode if eps else after_episode)

    RUN_COLUMNS = ["id", "env", "group", "aggregation", "mode", "seed", "status", "progress_step", "steps_total",
                   "performance", "error"]

    @app.get("/api/studies/{name}/runs.csv", response_class=PlainTextResponse, tags=["runs"])
    def runs_csv(name: str, s: Session = Depends(db)) -> Response:
        """The runs table as CSV."""
        return csv_response([r.model_dump() for r in list_runs(name, None, s)], RUN_COLUMNS, f"{name}-runs.csv")

    @app.get("/api/runs/{run_id}/points.csv", response_class=PlainTextResponse, tags=["runs"])
    def run_points_csv(run_id: int = RunId, s: Session = Depends(db)) -> Response:
        """A run's test points as CSV (W, choices and |TD| per member as columns)."""
        p = run_points(run_id, -1, 0, s)
        n = len(p.tests[0].weights) if p.tests else 0
        cols = ["step", "episode", "return", *(f"{k}{i}" for k in ("w", "choices", "td") for i in range(n))]
        rows = [{"step": t.step, "episode": t.episode, "return": t.ret,
                 **{f"w{i}": t.weights[i] for i in range(n)}, **{f"choices{i}": t.choices[i] for i in range(n)},
                 **{f"td{i}": t.mean_abs_td[i] for i in range(n)}} for t in p.tests]
        return csv_response(rows, cols, f"run-{run_id}-points.csv")

    @app.get("/api/studies/{name}/runs", response_model=list[S.RunRow], tags=["runs"])
    def list_runs(name: str, status: Optional[str] = None, s: Session = Depends(db)) -> list[S.RunRow]:
        """The runs of a study (id, cell, seed, state, performance), optionally of one state."""
        st = study_or_404(s, name)
        if status is not None and status not in ("pending", "running", "done", "failed"):
            raise HTTPException(422, "status must be pending, running, done or failed")
        q = select(Run).where(Run.study_id == st.id).order_by(Run.id)
        if status:
            q = q.where(Run.status == status)
        return [run_row(r) for r in s.scalars(q)]

    # ---------------------------------------------------------------------------------------------- pages
    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page_studies(request: Request) -> HTMLResponse:
        return templates.TemplateResponse(request, "studies.html", {})

    @app.get("/studies/{name}", response_class=HTMLResponse, include_in_schema=False)
    def page_study(name: str, request: Request, s: Session = Depends(db)) -> HTMLResponse:
        study_or_404(s, name)
        return templates.TemplateResponse(request, "study.html", {"name": name})

    @app.get("/runs/{run_id}", response_class=HTMLResponse, include_in_schema=False)
    def page_run(request: Request, run_id: int = RunId, s: Session = Depends(db)) -> HTMLResponse:
        run_or_404(s, run_id)
        return templates.TemplateResponse(request, "run.html", {"run_id": run_id})

    @app.get("/plotly.min.js", include_in_schema=False)
    def plotly() -> Response:
        return Response(plotly_js().read_bytes(), media_type="application/javascript",
                        headers={"Cache-Control": "max-age=86400"})

    return app
