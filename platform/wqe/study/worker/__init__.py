"""The worker: claim a pack of runs, train it, write its curves as it goes, record each run's end.

By concern: :mod:`.settings` (checkpoint folder and interval), :mod:`.writer` (the store writer and run
guard), :mod:`.resume` (which runs resume from which checkpoint), :mod:`.signals` (Ctrl-C while training or
claiming), :mod:`.pack` (one pack trained and recorded) and :mod:`.loop` (the worker loop). The local pool
of worker processes is an executor: :mod:`wqe.study.pool`.
"""

from wqe.study.errors import LeaseLost
from wqe.study.worker.loop import Worker, work
from wqe.study.worker.pack import train_claimed
from wqe.study.worker.settings import (CheckpointSettings, checkpoint_key, checkpoint_scope, checkpoint_settings,
                                       default_checkpoint_folder)
from wqe.study.worker.signals import ctrl_c_checkpoints, interrupts_deferred
from wqe.study.worker.writer import FLUSH_SECONDS, RunGuard, StoreWriter

__all__ = ["FLUSH_SECONDS", "CheckpointSettings", "LeaseLost", "RunGuard", "StoreWriter", "Worker",
           "checkpoint_key", "checkpoint_scope", "checkpoint_settings", "ctrl_c_checkpoints", "default_checkpoint_folder",
           "interrupts_deferred", "train_claimed", "work"]
