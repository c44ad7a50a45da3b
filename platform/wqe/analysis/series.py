"""Statistics over runs' test series: mean learning curves with 95% CIs (Fig. 4) and mean W / action-choice
traces (Fig. 5), downsampled for plotting.

Runs of one cell share a test schedule, so the runs' test points are aligned by test index: the value at index
``i`` is the mean (and Student-t CI, :func:`wqe.analysis.stats.mean_ci`) over the runs that have reached it.
Runs that are still training count with the points they have, so the curves grow while a study runs. The
functions here are pure: they take run and point records (:mod:`wqe.analysis.runs`), never a session.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Mapping, Optional, Protocol, Sequence

from wqe.analysis.runs import PointRecord, RunRecord
from wqe.analysis.stats import Estimate, mean_ci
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


@dataclass
class CellCurve:
    """One cell's mean learning curve."""

    env: str
    group: str
    aggregation: str
    mode: str
    curve: Curve


def cell_curves(runs: Sequence[RunRecord], points: Mapping[int, Sequence[PointRecord]], env: Optional[str] = None,
                group: Optional[str] = None, aggregation: Optional[str] = None, mode: Optional[str] = None,
                max_points: int = 400) -> list[CellCurve]:
    """The mean curve of every cell of ``runs`` matching the given fields (every cell is listed, even empty),
    over the cell's live runs' points."""
    cells: dict[tuple[str, str, str, str], list[int]] = defaultdict(list)
    for r in runs:
        if all(want is None or have == want for have, want in ((r.env, env), (r.group, group),
                                                                (r.aggregation, aggregation), (r.mode, mode))):
            live = cells[(r.env, r.group, r.aggregation, r.mode)]
            if r.status in LIVE:
                live.append(r.id)
    return [CellCurve(e, g, a, m, mean_curve(_points_of(points, ids), max_points))
            for (e, g, a, m), ids in sorted(cells.items())]


def ensemble_weights(runs: Sequence[RunRecord], points: Mapping[int, Sequence[PointRecord]], ensemble_id: int,
                     n_members: int, aggregation: str, mode: str, max_points: int = 400) -> WeightTrace:
    """Mean W and choice fractions over the live runs of one ensemble in one (aggregation, mode) cell (Fig. 5)."""
    ids = sorted(r.id for r in runs if r.ensemble_id == ensemble_id and r.aggregation == aggregation
                 and r.mode == mode and r.status in LIVE)
    return weight_trace(_points_of(points, ids), n_members, max_points)


def _points_of(points: Mapping[int, Sequence[PointRecord]], run_ids: list[int]) -> dict[int, Sequence[PointRecord]]:
    """The points of the given runs by run id, in run id order (runs without points absent)."""
    return {i: points[i] for i in sorted(run_ids) if points.get(i)}
