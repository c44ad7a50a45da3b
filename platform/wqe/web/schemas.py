"""Typed response models of the dashboard's JSON API (they are what /openapi.json describes)."""

from __future__ import annotations

from typing import Any, Literal, Optional

from pydantic import BaseModel, Field

from wqe.vocab import RunStatus


class NotFound(BaseModel):
    """The body of a 404: which study, run, ensemble or table does not exist."""

    detail: str


class Busy(BaseModel):
    """The body of a 503: too many heavy requests at once, and when to retry."""

    detail: str


class Counts(BaseModel):
    """Runs per state."""

    total: int
    pending: int
    running: int
    done: int
    failed: int
    pruned: int = Field(0, description="tuning trials their tuner's pruner stopped early")


class TunerProgress(BaseModel):
    """A tuner of a tuning study: its seeds, how many are finished, its trials by what was told to Optuna."""

    tuner: str
    seeds: int
    finished: int
    trials: int = Field(description="trials per seed (the budget)")
    queued: int
    complete: int
    pruned: int
    failed: int
    retrains: int


class StudySummary(BaseModel):
    """One study in the studies list."""

    name: str
    spec: str
    description: str
    created_at: str
    started_at: Optional[str]
    runs: Counts
    steps_done: int
    steps_total: int
    steps_per_second: Optional[float]
    eta_seconds: Optional[float]
    kind: Literal["ensembles", "tuning"] = "ensembles"
    tuners: list[TunerProgress] = Field(default_factory=list, description="a tuning study's tuners (else empty)")


class StudyVersion(BaseModel):
    """A cheap cursor over a study's data: it changes whenever a run changes state or stores a point."""

    version: str


class Cell(BaseModel):
    """A cell of a study: env, member group, aggregation, training mode."""

    env: str
    group: str
    aggregation: str
    mode: str


class FailedRun(Cell):
    """A failed run and why."""

    run_id: int
    seed: int
    error: Optional[str]


class CellCoverage(Cell):
    """Runs per state in one cell: what the cell's statistics are made of so far."""

    total: int
    pending: int
    running: int
    done: int
    failed: int
    pruned: int = 0


class TuningTables(BaseModel):
    """A tuning study's ``tuning`` and ``trials`` tables (docs/studies.md), non-finite numbers null."""

    columns: list[str]
    rows: list[dict[str, Any]]
    trial_columns: list[str]
    trials: list[dict[str, Any]]


class MemberInfo(BaseModel):
    """One member of an ensemble, labelled by its hyperparameters."""

    position: int
    label: str
    role: str
    algo: str = Field(description="the member's learner: ddpg, td3 or sac")
    config: dict[str, Any]


class EnsembleInfo(BaseModel):
    """One ensemble of a study."""

    id: int
    env: str
    group: str
    members: list[MemberInfo]


class StudyEstimate(BaseModel):
    """What ``platform study create`` estimated the study would cost (``platform study estimate``), on which
    machine and when."""

    cpu_hours: float
    wall_seconds: float = Field(description="on ``workers`` workers, the queue's packing counted")
    workers: int
    peak_memory_mb: float = Field(description="per worker, its replay buffers full")
    checkpoint_mb: float = Field(description="checkpoint files on disk at the peak")
    machine: str = Field(description="CPU model (torch's CPU capability), device")
    cpu_model: str
    cpu_capability: str
    device: str
    measured_at: str


class StudyDetail(BaseModel):
    """A study: summary, spec, its axes, its ensembles, its cells' run counts and (the first 100) failed runs."""

    summary: StudySummary
    spec: dict[str, Any]
    overrides: dict[str, Any]
    envs: list[str]
    groups: list[str]
    aggregations: list[str] = Field(description="the cells' aggregation labels: each strategy, then its factor "
                                    "levels' variants (STRATEGY@NAME=VALUE, STRATEGY@env)")
    modes: list[str]
    factors: dict[str, list[Any]] = Field(default_factory=dict, description="run settings crossed with the "
                                          "aggregations: name -> levels, the first the unlabelled baseline")
    factors_text: str = Field("", description="the factors and their labels in one line (empty without factors)")
    ensembles: list[EnsembleInfo]
    cells: list[CellCoverage]
    failed: list[FailedRun]
    estimate: Optional[StudyEstimate] = Field(None, description="the estimate recorded when the study was created "
                                              "(null without one)")


class Tables(BaseModel):
    """The analysis tables of a study (column names as in the CSV exports; non-finite numbers are null)."""

    columns: dict[str, list[str]]
    final: list[dict[str, Any]]
    regret: list[dict[str, Any]]
    regret_groups: list[dict[str, Any]]
    paired: list[dict[str, Any]]
    equivalence: list[dict[str, Any]]
    robust: list[dict[str, Any]]


class CellCurve(Cell):
    """Mean test return with a 95% CI band over the runs of one cell, downsampled."""

    runs: int
    step: list[int]
    mean: list[Optional[float]]
    ci_low: list[Optional[float]]
    ci_high: list[Optional[float]]


class WeightTrace(Cell):
    """Mean W and action-choice fraction per member over training, for one ensemble and cell."""

    ensemble_id: int
    runs: int
    step: list[int]
    members: list[MemberInfo]
    weights: list[list[Optional[float]]]  # [member][point]
    choice_fraction: list[list[Optional[float]]]


class PairPoint(BaseModel):
    """One pairing unit's performance under two aggregations: an ensemble (mean of ``runs`` matched replicates)
    or one run pair (``replicate`` set)."""

    group: str
    replicate: Optional[int]
    runs: int
    a: float
    b: float


class Pairs(BaseModel):
    """Paired points for two aggregations, with means, CIs and the paired difference (the paired table's row)."""

    env: str
    mode: str
    a: str
    b: str
    unit: Literal["ensemble", "run"]
    n: int
    points: list[PairPoint]
    mean_a: Optional[float]
    ci_a: list[Optional[float]]
    mean_b: Optional[float]
    ci_b: list[Optional[float]]
    mean_diff: Optional[float]
    ci_diff: list[Optional[float]]
    p_value: Optional[float] = Field(description="the paired t-test behind ci_diff (two-sided); Holm's adjustment "
                                     "belongs to the paired table's family of rows, its p_holm")


class RunRow(Cell):
    """One run in a study's runs table."""

    id: int
    seed: int
    status: RunStatus
    progress_step: int
    steps_total: int
    performance: Optional[float]
    error: Optional[str]


class RunInfo(RunRow):
    """One run: its cell, state, members and error."""

    study: str
    attempts: int
    worker: Optional[str]
    config: dict[str, Any]
    members: list[MemberInfo]


class TestPointOut(BaseModel):
    """One test point of a run."""

    __test__ = False  # not a pytest class

    idx: int
    step: int
    episode: int
    ret: Optional[float]
    weights: list[Optional[float]]
    choices: list[int]
    mean_abs_td: list[Optional[float]]


class EpisodeOut(BaseModel):
    """One training episode of a run."""

    episode: int
    step: int
    ret: Optional[float]


class RunPoints(BaseModel):
    """Points of a run after the given cursors; pass ``next_test``/``next_episode`` back to get only new ones."""

    status: RunStatus
    progress_step: int
    tests: list[TestPointOut]
    episodes: list[EpisodeOut]
    next_test: int
    next_episode: int
