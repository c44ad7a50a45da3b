"""A tuning study's tables: tuning curves against the ensembles, at their cost, from the stored curves.

Every number is recomputed from the stored test points and run rows (not from what was told to Optuna), so
the tables and Optuna's records can be checked against each other. The functions here are pure: they take a
study's records (:class:`wqe.analysis.runs.StudyRecords`), never a session.

- A trial's *value* is its performance (the mean of its last ``metric_window`` tests after step 0), defined
  for a done trial with a finite one; pruned and failed trials have none and are never "best".
- A trial's *environment steps* are the steps it trained: ``steps`` if it ran to the end, the step of its
  last test point if it was pruned there, the progress it recorded if it failed. Its *compute* is its
  ``compute_seconds``: the wall time of the single-threaded worker processes that trained it, each pack's
  time shared equally among the pack's runs.
- A stream's best-so-far after k trials is the best value among its first k trials (by trial number), with
  the environment steps and compute those k trials spent; it is defined once the first k have all ended.

The ``tuning`` table (CSV columns: env, kind, method, versus, seed, trials, env_steps, compute_hours, n,
mean, ci_low, ci_high) has rows of these kinds:

- ``stream``: one tuner seed's best-so-far after ``trials`` trials (n = 1, no CI).
- ``tuner``: a tuner's best-so-far after ``trials`` trials, mean and 95% t-interval across the seeds that
  have one (n counts them: a seed whose first k trials all failed or were pruned has no best yet and is left
  out at that k, so a tuner's failures show as a smaller n); env_steps and compute_hours are their means.
  This is the tuner's own (selection-biased) score of its pick.
- ``retrain``: the pick of each seed's full budget retrained on fresh seeds: per seed the mean over its
  retrain runs that completed with a finite performance (a failed retrain is left out and shows in the
  ``trials`` table), then mean and CI across seeds; env_steps and compute_hours are the tuning budget's (the
  retrains are the measurement, not part of the cost). The honest number for tuning.
- ``ensemble``: an aggregation's ensembles drawn from the same space, one row per mode (``method`` is the
  aggregation, with the mode in parentheses unless it is online): per ensemble the mean over its runs, then
  mean and CI across ensembles; env_steps and compute_hours are one run's (n members' compute).
- ``equal_steps`` / ``equal_compute``: for each tuner (``method``) and ensemble aggregation (``versus``), the
  tuner's best-so-far at the largest number of trials whose mean environment steps (compute) do not exceed
  one ensemble run's: the tuner at the ensemble's cost. No row where even one trial costs more.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Optional, Sequence

from wqe.analysis.runs import PointRecord, RunRecord, StudyRecords, TrialRecord, run_performances
from wqe.analysis.stats import mean_ci
from wqe.measure import performance
from wqe.vocab import RANDOM_PREFIX, RETRAIN, TRIAL, RunStatus

TUNING_COLUMNS = ["env", "kind", "method", "versus", "seed", "trials", "env_steps", "compute_hours", "n", "mean",
                  "ci_low", "ci_high"]
TRIAL_COLUMNS = ["run_id", "env", "tuner", "seed", "role", "trial", "status", "told", "env_steps",
                 "compute_seconds", "value", "best_so_far"]
ENDED = (RunStatus.done.value, RunStatus.failed.value, RunStatus.pruned.value)


@dataclass
class TrialRow:
    """One trial or retrain run of a stream, with what was recomputed from its stored points."""

    run_id: int
    env: str
    tuner: str
    seed: int
    role: str
    number: int
    status: str
    told: str
    env_steps: Optional[int]
    compute_seconds: Optional[float]
    value: Optional[float]
    params: dict[str, Any]
    best_so_far: Optional[float] = None


def trial_rows(data: StudyRecords) -> list[TrialRow]:
    """Every trial and retrain run of the study, ordered by tuner, seed, role (trials first) and number."""
    runs = {r.id: r for r in data.runs}
    out = [_trial_row(t, runs[t.run_id], data.points_of(t.run_id), data.spec.metric_window) for t in data.trials]
    tuners = list(data.spec.tuning.tuners) if data.spec.tuning else []
    out.sort(key=lambda r: (tuners.index(r.tuner) if r.tuner in tuners else len(tuners), r.tuner, r.seed,
                            r.role != TRIAL, r.number, r.run_id))
    for _, group in _streams(out).items():
        best = None
        for r in group:
            if r.status not in ENDED:
                break
            if r.value is not None and (best is None or r.value > best):
                best = r.value
            r.best_so_far = best
    return out


def _trial_row(t: TrialRecord, run: RunRecord, pts: Sequence[PointRecord], window: int) -> TrialRow:
    """A trial's row: its value and environment steps recomputed from its run and stored points."""
    value = steps = None
    if run.status == RunStatus.done:
        v = performance(pts, window)
        value = v if math.isfinite(v) else None
        steps = run.steps_total
    elif run.status == RunStatus.pruned:
        steps = max((p.step for p in pts), default=0)
    elif run.status == RunStatus.failed:
        steps = int(run.progress_step or 0)
    return TrialRow(run.id, run.env, t.tuner, t.seed, t.role, t.number, str(run.status), t.told, steps,
                    run.compute_seconds, value, dict(t.params))


def _streams(rows: list[TrialRow]) -> dict[tuple[str, int], list[TrialRow]]:
    """The trials (retrains left out) of each (tuner, seed), by trial number."""
    out: dict[tuple[str, int], list[TrialRow]] = defaultdict(list)
    for r in rows:
        if r.role == TRIAL:
            out[(r.tuner, r.seed)].append(r)
    for group in out.values():
        group.sort(key=lambda r: r.number)
    return out


def _stream_curve(group: list[TrialRow]) -> list[tuple[int, float, float, Optional[float]]]:
    """(k, env steps, compute hours, best so far) after each of the first k ended trials."""
    out, steps, hours = [], 0, 0.0
    for k, r in enumerate(group, start=1):
        if r.status not in ENDED:
            break
        steps += r.env_steps or 0
        hours += (r.compute_seconds or 0.0) / 3600.0
        out.append((k, steps, hours, r.best_so_far))
    return out


def _row(env: str, kind: str, method: str, values: list[float], trials: Optional[int], env_steps: float,
         hours: float, seed: Any = "", versus: str = "") -> dict[str, Any]:
    est = mean_ci(values)
    return dict(env=env, kind=kind, method=method, versus=versus, seed=seed, trials=trials, env_steps=env_steps,
                compute_hours=hours, n=est.n, mean=est.mean, ci_low=est.ci_low, ci_high=est.ci_high)


def tuning_table(data: StudyRecords) -> list[dict[str, Any]]:
    """The ``tuning`` table (module docstring); empty for a study that is not a tuning study."""
    if not data.spec.is_tuning:
        return []
    rows = trial_rows(data)
    env = data.spec.envs[0]
    out: list[dict[str, Any]] = []
    curves = {key: _stream_curve(group) for key, group in _streams(rows).items()}
    for (tuner, seed), curve in curves.items():
        for k, steps, hours, best in curve:
            out.append(_row(env, "stream", tuner, [best] if best is not None else [], k, steps, hours, seed))
    tuners = list(dict.fromkeys(t for t, _ in curves))
    per_tuner: dict[str, dict[int, list[tuple[int, float, float]]]] = {}
    for tuner in tuners:
        by_k: dict[int, list[tuple[int, float, float]]] = defaultdict(list)
        for (t, _), curve in curves.items():
            if t == tuner:
                for k, steps, hours, best in curve:
                    if best is not None:
                        by_k[k].append((steps, hours, best))
        per_tuner[tuner] = by_k
        for k in sorted(by_k):
            pts = by_k[k]
            out.append(_row(env, "tuner", tuner, [b for _, _, b in pts], k, _mean([s for s, _, _ in pts]),
                            _mean([h for _, h, _ in pts])))
    budget = data.spec.tuning.trials
    for tuner in tuners:
        picks, steps, hours = [], [], []
        for (t, seed), curve in curves.items():
            if t != tuner:
                continue
            vals = [r.value for r in rows if r.role == RETRAIN and r.tuner == t and r.seed == seed
                    and r.value is not None]
            if vals and curve and curve[-1][0] == budget:
                picks.append(sum(vals) / len(vals))
                steps.append(curve[-1][1])
                hours.append(curve[-1][2])
        out.append(_row(env, "retrain", tuner, picks, budget, _mean(steps), _mean(hours)))
    ensembles = ensemble_rows(data)
    out += ensembles
    for ens in ensembles:
        for tuner in tuners:
            by_k = per_tuner[tuner]
            for kind, col in (("equal_steps", 0), ("equal_compute", 1)):
                cost = ens["env_steps"] if col == 0 else ens["compute_hours"]
                fits = [k for k in sorted(by_k) if _mean([p[col] for p in by_k[k]]) <= cost * (1 + 1e-9)]
                if fits and math.isfinite(cost):
                    k = fits[-1]
                    pts = by_k[k]
                    out.append(_row(env, kind, tuner, [b for _, _, b in pts], k, _mean([s for s, _, _ in pts]),
                                    _mean([h for _, h, _ in pts]), versus=ens["method"]))
    return out


def ensemble_rows(data: StudyRecords) -> list[dict[str, Any]]:
    """The ``ensemble`` rows: each aggregation's random ensembles (online), one unit per ensemble."""
    cost = {r.id: r.compute_seconds for r in data.runs
            if r.status == RunStatus.done and r.group.startswith(RANDOM_PREFIX)}
    by: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    hours: dict[str, list[float]] = defaultdict(list)
    for p in run_performances(data.runs, data.points, data.spec.metric_window):
        if p.run_id in cost and math.isfinite(p.performance):
            # One row per aggregation and mode (the method names a mode other than online).
            method = p.aggregation if p.mode == "online" else f"{p.aggregation} ({p.mode})"
            by[method][p.group].append(p.performance)
            if cost[p.run_id] is not None:
                hours[method].append(cost[p.run_id] / 3600.0)
    env = data.spec.envs[0]
    return [_row(env, "ensemble", agg, [sum(v) / len(v) for v in groups.values()], 1, float(data.spec.steps[env]),
                 _mean(hours[agg])) for agg, groups in sorted(by.items())]


def _mean(x: list[float]) -> float:
    return sum(x) / len(x) if x else float("nan")


def trials_table(data: StudyRecords) -> tuple[list[str], list[dict[str, Any]]]:
    """The ``trials`` table: every trial and retrain with its hyperparameters (one column each)."""
    if not data.spec.is_tuning:
        return list(TRIAL_COLUMNS), []
    rows = trial_rows(data)
    names = sorted({k for r in rows for k in r.params})
    out = []
    for r in rows:
        out.append(dict(run_id=r.run_id, env=r.env, tuner=r.tuner, seed=r.seed, role=r.role, trial=r.number,
                        status=r.status, told=r.told, env_steps=r.env_steps, compute_seconds=r.compute_seconds,
                        value=r.value, best_so_far=r.best_so_far,
                        **{k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in r.params.items()}))
    return [*TRIAL_COLUMNS, *names], out
