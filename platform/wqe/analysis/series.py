"""Statistics over runs' test series: mean learning curves with 95% CIs (Fig. 4) and mean W / action-choice
traces (Fig. 5), downsampled for plotting.

Runs of one cell share a test schedule, so the runs' test points are aligned by test index: the value at index
``i`` is the mean (and Student-t CI, :func:`wqe.analysis.stats.mean_ci`) over the runs that have reached it.
Runs that are still training count with the points they have, so the curves grow while a study runs.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Mapping, Optional, Protocol, Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.analysis.stats import Estimate, mean_ci
from wqe.store.models import Ensemble, Run, Study, TestPoint
from wqe.vocab import RunStatus

#: Runs whose points the curves show: finished ones and those still training (failed runs are left out).
LIVE = (RunStatus.done.value, RunStatus.running.value)


class _Point(Protocol):
    idx: int
    step: int
    ret: float
    weights: list
    choices: list


def downsample(n: int, max_points: int) -> list[int]:
    """Evenly spaced indices into n points, at most ``max_points``, always keeping the first and last."""
    if n <= max_points:
        return list(range(n))
    step = (n - 1) / (max_points - 1)
    return sorted({round(i * step) for i in range(max_points)})


def by_test_index(points: Mapping[int, Sequence[_Point]],
                  max_points: int) -> tuple[dict[int, list[_Point]], list[int]]:
    """The runs' test points grouped by test index, and the downsampled indices to show."""
    by_idx: dict[int, list[_Point]] = defaultdict(list)
    for plist in points.values():
        for tp in plist:
            by_idx[tp.idx].append(tp)
    idxs = sorted(by_idx)
    return by_idx, [idxs[i] for i in downsample(len(idxs), max_points)]


@dataclass
class Curve:
    """Mean test return with a 95% CI at each shown test index, over ``runs`` runs."""

    runs: int
    step: list[int]
    estimates: list[Estimate]


def mean_curve(points: Mapping[int, Sequence[_Point]], max_points: int) -> Curve:
    """Mean and 95% t-interval of the test return over runs at each test index (``points``: run id -> points)."""
    by_idx, keep = by_test_index(points, max_points)
    return Curve(runs=sum(1 for p in points.values() if p), step=[by_idx[i][0].step for i in keep],
                 estimates=[mean_ci([tp.ret for tp in by_idx[i]]) for i in keep])


@dataclass
class WeightTrace:
    """Mean critic weight W and mean fraction of test steps each member's action was chosen, per test index."""

    runs: int
    step: list[int]
    weights: list[list[Optional[float]]]  # [member][point]
    choice_fraction: list[list[Optional[float]]]


def weight_trace(points: Mapping[int, Sequence[_Point]], n_members: int, max_points: int) -> WeightTrace:
    """Per member and test index: mean W over runs (runs without a W left out) and mean choice fraction."""
    by_idx, keep = by_test_index(points, max_points)
    w: list[list[Optional[float]]] = [[None] * len(keep) for _ in range(n_members)]
    c: list[list[Optional[float]]] = [[None] * len(keep) for _ in range(n_members)]
    for j, i in enumerate(keep):
        group = by_idx[i]
        for k in range(n_members):
            ws = [tp.weights[k] for tp in group if k < len(tp.weights) and tp.weights[k] is not None]
            # A test with no chosen action (an empty episode) counts as 0 for everyone, not as a division by 0.
            fr = [(tp.choices[k] if k < len(tp.choices) else 0) / max(sum(tp.choices), 1) for tp in group]
            w[k][j] = sum(ws) / len(ws) if ws else None
            c[k][j] = sum(fr) / len(fr) if fr else None
    return WeightTrace(runs=sum(1 for p in points.values() if p), step=[by_idx[i][0].step for i in keep],
                       weights=w, choice_fraction=c)


def points_of_runs(session: Session, run_ids: Sequence[int]) -> dict[int, list[TestPoint]]:
    """The stored test points of the given runs, in test order, by run id (runs without points are absent)."""
    pts: dict[int, list[TestPoint]] = defaultdict(list)
    for tp in session.scalars(select(TestPoint).where(TestPoint.run_id.in_(list(run_ids)))
                              .order_by(TestPoint.run_id, TestPoint.idx)):
        pts[tp.run_id].append(tp)
    return dict(pts)


@dataclass
class CellCurve:
    """One cell's mean learning curve."""

    env: str
    group: str
    aggregation: str
    mode: str
    curve: Curve


def cell_curves(session: Session, study: Study, env: Optional[str] = None, group: Optional[str] = None,
                aggregation: Optional[str] = None, mode: Optional[str] = None,
                max_points: int = 400) -> list[CellCurve]:
    """The mean curve of every cell of ``study`` matching the given fields (every cell is listed, even empty)."""
    q = select(Run.env, Run.group_name, Run.aggregation, Run.mode).where(Run.study_id == study.id).distinct()
    for col, val in ((Run.env, env), (Run.group_name, group), (Run.aggregation, aggregation), (Run.mode, mode)):
        if val is not None:
            q = q.where(col == val)
    out = []
    for e, g, a, m in sorted(session.execute(q).all()):
        ids = session.scalars(select(Run.id).where(Run.study_id == study.id, Run.env == e, Run.group_name == g,
                                                   Run.aggregation == a, Run.mode == m, Run.status.in_(LIVE))).all()
        out.append(CellCurve(e, g, a, m, mean_curve(points_of_runs(session, ids), max_points)))
    return out


def ensemble_weights(session: Session, ensemble: Ensemble, aggregation: str, mode: str,
                     max_points: int = 400) -> WeightTrace:
    """Mean W and choice fractions over the runs of one ensemble in one (aggregation, mode) cell (Fig. 5)."""
    ids = session.scalars(select(Run.id).where(Run.ensemble_id == ensemble.id, Run.aggregation == aggregation,
                                               Run.mode == mode, Run.status.in_(LIVE))).all()
    return weight_trace(points_of_runs(session, ids), len(ensemble.members), max_points)
