"""Starting a study's workers: what to do before they start, and which executor runs them."""

from __future__ import annotations

from typing import Callable

from sqlalchemy.orm import Session

from wqe.store.models import Study
from wqe.stored_spec import StoredSpec
from wqe.study import queue, remaining, tuning
from wqe.study.executors import Executor
from wqe.study.pool import LocalPool
from wqe.study.txn import transaction
from wqe.study.worker import CheckpointSettings


def prepare_run(session_factory: Callable[[], Session], study: Study) -> int:
    """Before workers start: hand dead workers' runs back, tell and ask the tuners (trials that ended while no
    worker ran); returns the runs the workers can expect now (:func:`remaining.expected_runs`)."""
    transaction(session_factory, queue.reap, what="reaping expired leases")
    spec = StoredSpec.of(study)
    parallel = 0
    if spec.is_tuning and spec.tuning is not None:
        tuning.advance(session_factory, [study.id])
        parallel = spec.tuning.parallel
    return transaction(session_factory, remaining.expected_runs, study.id, parallel, what="counting pending runs")


def local_executor(url: str, study_ids: list[int] | None, workers: int, device: str, pack: int,
                   checkpoints: CheckpointSettings | None) -> Executor:
    """Worker processes on this machine."""
    return LocalPool(url, study_ids, workers, device, pack, checkpoints)


def ray_executor(url: str, study_ids: list[int] | None, workers: int | None, address: str | None, gpus: float,
                 device: str, checkpoints: CheckpointSettings | None) -> Executor:
    """Workers as Ray actors (the optional ``ray`` extra); RayMissing without Ray."""
    from wqe.study.ray_executor import RayExecutor

    return RayExecutor(url, study_ids, workers, address, gpus, device=device, checkpoints=checkpoints)
