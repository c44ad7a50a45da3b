"""Tuning studies: tuning one member over a space with Optuna, against ensembles drawn from that space.

The paper's claim is that an online weighted ensemble decreases the hyperparameter tuning effort; a study of
``kind = "tuning"`` measures it. Its ``[tuning]`` table names tuners (a sampler, TPE or random search,
optionally with a pruner on the intermediate test returns: Hyperband or successive halving), each run with
``seeds`` independent seeds (*streams*). Each stream is one Optuna study in Optuna's own RDB storage on the
study's database URL (``optuna-dashboard URL`` opens them), named ``STUDY/TUNER/seed-K``.

How a stream goes (:func:`advance`, called by every worker between packs, so no driver process is needed):

- It asks a batch of ``parallel`` trials through Optuna's ask-and-tell API (TPE's constant liar treats the
  batch's pending trials as bad, so a batch spreads out) and queues each trial as a run of a one-member
  ensemble. Workers train trial runs like any other, in packs with other runs.
- A trial whose run ended is told: done with a finite performance: COMPLETE with it (the mean of its last
  ``metric_window`` tests, as for every run); failed (its member diverged, its task raised or returned a
  NaN, a worker kept dying: the queue's ``max_attempts``) or a non-finite performance: FAIL; stopped by the
  pruner: PRUNED. The tuner goes on either way. A run whose worker died is retried by the queue first (it resumes
  from its checkpoint) and told once, when it has ended.
- When every trial of a batch is told, the next batch is asked: a stream is a sequence of batches, so its
  trials are the same whatever the workers' timing (a pruner's decision with ``parallel > 1`` can depend on
  which trial of a batch reaches a rung first, as in Optuna itself).
- When all ``trials`` are told, the best COMPLETE trial is retrained on ``retrain`` fresh seeds (seeds no
  trial and no ensemble run used), so selection bias does not flatter tuning.

Never asked or told twice: a stream is advanced only by whoever holds its lease (a conditional UPDATE of
``wqe_tuners``, like a run's claim), a tell skips a trial Optuna already has finished, and a trial asked by
a worker that died before queueing its run is adopted (queued) by the next advance.

Inside the worker (:class:`TrialWatch`), after each test point: a trial whose member diverged stops and is
told FAIL; a trial with a pruner reports its running performance and may be pruned there.

The modules, by concern:

- :mod:`~wqe.study.tuning.adapter`: the Optuna adapter, the only module that touches Optuna (storages,
  samplers, pruners, create/load/copy/delete, ask/tell, a trial's id);
- :mod:`~wqe.study.tuning.streams`: starting a study's streams and advancing them (four phases);
- :mod:`~wqe.study.tuning.lease`: a stream's lease;
- :mod:`~wqe.study.tuning.watch`: the trial watch inside a worker;
- the seeds of trials, retrains and samplers are in :mod:`wqe.study.seeds`.
"""

from wqe.study.tuning.adapter import make_pruner, optuna_storage, split_tuner, storage_url
from wqe.study.lease import STREAM_LEASE_S
from wqe.study.tuning.streams import (advance, check_free, in_progress, open_streams, space_of,
                                      start, stream_name)
from wqe.study.tuning.watch import TrialWatch, test_returns, watches_for

__all__ = ["STREAM_LEASE_S", "TrialWatch", "advance", "check_free", "in_progress", "make_pruner",
           "open_streams", "optuna_storage", "space_of", "split_tuner", "start", "storage_url", "stream_name",
           "test_returns", "watches_for"]
