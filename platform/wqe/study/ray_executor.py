"""Running a study's workers as Ray actors (the optional ``ray`` extra): ``study run NAME --executor ray``.

Ray places the workers (one CPU each by default, a fraction of a GPU with ``gpus_per_worker``) on a cluster
that already exists (``address``: ``auto``, ``ray://host:port``, else ``$RAY_ADDRESS``) or on a local one it
starts, whose workers run at niceness 0 (Ray's default is 15). Each actor runs
the ordinary worker loop (:func:`wqe.study.worker.work`): it claims packs from the same database queue, with
the same leases, heartbeats, reaper and checkpoints as a ``platform worker`` anywhere, so Ray workers, plain
workers and ``study run`` can share one study safely. The database stays the single source of truth.

Failures: when an actor dies (its process crashed, its node went away, ``ray.kill``), Ray tells the driver
(the pending call fails), which hands the dead worker's runs back to the queue at once (it knows that process
is gone, wherever it ran) and starts a new actor while runs are pending, up to ``MAX_RESTARTS`` per worker.
Ray's own actor restarts (``max_restarts``) are not used: calls to an actor Ray was restarting after its
process was killed hung here (Ray 2.61), while a new actor starts in seconds. A run is never trained twice at once: the dead process trains nothing, and a claim is a
conditional update only one worker wins. Stopping (Ctrl-C, SIGTERM or SIGHUP in the driver): each actor is asked to
checkpoint its pack at the end of the current step and give its runs back; after ``STOP_GRACE_S``, or at
once on a second signal, the rest are killed (their runs come back from their last periodic checkpoint).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

from wqe.study import queue, remaining
from wqe.study.executors import Executor
from wqe.study.lease import owner_id
from wqe.study.txn import transaction
from wqe.study.worker import CheckpointSettings, checkpoint_settings
from wqe.study.worker.signals import stop_signals_as_ctrl_c

#: Dead or failed workers the driver replaces, per worker asked for, before it gives up.
MAX_RESTARTS = 3
#: Seconds the driver waits for stopped actors to checkpoint and give their runs back before killing them.
STOP_GRACE_S = 60.0
#: Ray settings of a local cluster this executor starts: its workers at niceness 0, not Ray's 15, at which any
#: other busy process on the host starves the actors (about 4% of a core each beside two nice-0 trainers).
LOCAL_SYSTEM_CONFIG = {"worker_niceness": 0}
log = logging.getLogger(__name__)


class RayMissing(RuntimeError):
    """Ray is not installed; the message says how to get it (one line)."""


class RayWorkersFailed(RuntimeError):
    """The workers kept dying or failing; the study is not finished (one line)."""


def _absolute(url: str) -> str:
    # Actors on other hosts, or in other folders, must open the driver's database, not one of their own.
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    db = parsed.database
    if parsed.get_backend_name() == "sqlite" and db and db != ":memory:" and not db.startswith("file:"):
        return parsed.set(database=str(Path(db).expanduser().resolve())).render_as_string(hide_password=False)
    return url


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayMissing("the Ray executor needs Ray: pip install -e '.[ray]' (or pip install 'ray>=2.9')") from None
    return ray


class RayWorker:
    """The body of a Ray actor: one worker process of the queue, stoppable from the driver.

    The actor runs two calls at once (``max_concurrency=2``): :meth:`work` trains, :meth:`stop` asks it to stop.
    """

    def __init__(self) -> None:
        import torch

        torch.set_num_threads(1)  # one thread per worker, as every wqe worker (it asked Ray for one CPU)
        self._stop = threading.Event()

    def where(self) -> tuple[str, str]:
        """This actor's worker id in the queue (:func:`~wqe.study.lease.owner_id`, the pid last) and its Ray node."""
        import ray

        return owner_id(), ray.get_runtime_context().get_node_id()

    def work(self, url: str, study_ids: list[int] | None, device: str, pack: int,
             checkpoints: CheckpointSettings | None) -> int:
        """The worker loop until the queue is empty (or :meth:`stop`); returns the runs it ended."""
        from wqe.logs import configure_from_env
        from wqe.study.worker import work

        configure_from_env()
        try:
            return work(url, study_ids, device=device, pack=pack, checkpoints=checkpoints, stop=self._stop)
        except KeyboardInterrupt:
            return -1  # stopped: its runs went back to the queue, checkpointed

    def stop(self) -> None:
        """Ask the running :meth:`work` to checkpoint its pack, give its runs back and return."""
        self._stop.set()


class RayExecutor(Executor):
    """A study's workers as Ray actors: start them, watch them, replace the dead, stop them."""

    where = " on Ray"

    def __init__(self, url: str, study_ids: list[int] | None, workers: int | None = None, address: str | None = None,
                 gpus_per_worker: float = 0.0, cpus_per_worker: float = 1.0, device: str = "cpu", pack: int = 1,
                 checkpoints: CheckpointSettings | None = None, init_kwargs: dict[str, Any] | None = None) -> None:
        ray = _ray()
        if gpus_per_worker < 0 or cpus_per_worker <= 0:
            raise ValueError("--gpus-per-worker must be 0 or more, and a worker needs a positive number of CPUs")
        if device.startswith("cuda") and gpus_per_worker == 0:
            raise ValueError("Ray workers on cuda need a GPU share: give --gpus-per-worker (e.g. 1, or 0.25)")
        self.ray = ray
        self.owns_ray = not ray.is_initialized()  # a local cluster this executor started, or a connection
        if self.owns_ray:
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if address:
                kwargs["address"] = address
            elif not os.environ.get("RAY_ADDRESS"):
                # A local cluster of its own, its actors at the priority of the local pool's processes.
                kwargs.update(address="local", _system_config=LOCAL_SYSTEM_CONFIG)
            ray.init(**{**kwargs, **(init_kwargs or {})})
            # ray.init makes SIGTERM exit the driver at once (leaving the actors' runs running): make it, and
            # SIGHUP, the graceful stop of Ctrl-C again (the driver's main thread only; no-op elsewhere).
            stop_signals_as_ctrl_c()
        self.url, self.study_ids, self.pack = _absolute(url), study_ids, pack
        checkpoints = checkpoints or checkpoint_settings(url)
        if checkpoints.folder:
            checkpoints = replace(checkpoints, folder=str(Path(checkpoints.folder).expanduser().resolve()))
        self.checkpoints = checkpoints
        # Ray shows an actor only the GPUs it was given, as device 0 onwards.
        self.device = "cuda" if gpus_per_worker > 0 else device
        room = ray.cluster_resources()
        fits = int(room.get("CPU", 0) // cpus_per_worker)
        if gpus_per_worker > 0:
            fits = min(fits, int(room.get("GPU", 0) // gpus_per_worker))
        if fits < 1:
            raise ValueError(f"the Ray cluster has no room for one worker of {cpus_per_worker:g} CPU and "
                             f"{gpus_per_worker:g} GPU (it has {room.get('CPU', 0):g} CPUs, {room.get('GPU', 0):g} GPUs)")
        if workers is not None and workers > fits:
            log.warning("the Ray cluster has room for %d workers now; the other %d start when it grows", fits,
                        workers - fits)
        self.workers = workers if workers is not None else fits
        # Settings that must agree across the cluster; each node keeps its other WQE_* variables.
        env = {k: os.environ[k] for k in ("WQE_LOG_LEVEL", "WQE_LEASE_SECONDS", "WQE_MAX_ATTEMPTS", "WQE_ENV_MODULES")
               if k in os.environ}
        self.actor_class = ray.remote(RayWorker).options(
            num_cpus=cpus_per_worker, num_gpus=gpus_per_worker, max_restarts=0, max_task_retries=0,
            max_concurrency=2, runtime_env={"env_vars": env} if env else None)
        from wqe.store.engine import make_engine, sessions

        self._sessions = sessions(make_engine(self.url))  # one engine for the driver's every query
        self.actors: list[Any] = []
        self.failures = 0
        self._calls: dict[Any, tuple[Any, Any]] = {}  # pending work() call -> (actor, its where() call)

    def close(self) -> None:
        """Let go of the actors, and disconnect from Ray (or shut down the local cluster) if this started it."""
        for actor in self.actors:
            try:
                self.ray.kill(actor)
            except Exception:  # noqa: BLE001 - already gone
                pass
        self.actors = []
        if self.owns_ray:
            self.ray.shutdown()

    def _start(self) -> None:
        # Nothing here waits for the actor to be placed: on a full cluster it starts when room frees up.
        actor = self.actor_class.remote()
        self.actors.append(actor)
        where = actor.where.remote()
        call = actor.work.remote(self.url, self.study_ids, self.device, self.pack, self.checkpoints)
        self._calls[call] = (actor, where)

    def _placed(self) -> bool:
        """Whether an actor with a pending work() call has started (answered where()): it will return."""
        wheres = [where for _, where in self._calls.values()]
        ready, _ = self.ray.wait(wheres, num_returns=len(wheres), timeout=0)
        return bool(ready)

    def _worker_id(self, where: Any) -> str | None:
        try:
            return self.ray.get(where, timeout=10)[0]
        except Exception:  # noqa: BLE001 - it never started (or died before it said): it holds no runs
            return None

    def _open_runs(self) -> int:
        """Runs of the study not yet over (pending, or running anywhere), plus one while a tuner may queue more."""
        return transaction(self._sessions, remaining.open_runs, self.study_ids, what="counting open runs")

    def _work_left(self) -> bool:
        return transaction(self._sessions, remaining.work_left, self.study_ids, what="counting pending runs")

    def _reap(self, dead: set[str]) -> None:
        transaction(self._sessions, queue.reap, queue.MAX_ATTEMPTS, None, dead, what="reaping dead workers")

    def _bury(self, actor: Any, where: Any) -> None:
        # Kill it first (a worker Ray calls unavailable may still be alive), then hand its runs back.
        wid = self._worker_id(where)
        try:
            self.ray.kill(actor)
        except Exception:  # noqa: BLE001 - already gone
            pass
        if actor in self.actors:
            self.actors.remove(actor)
        time.sleep(1.0)  # ray.kill is asynchronous: let the process go before its runs change hands
        self._reap({wid} if wid else set())

    def run(self, on_tick: Callable[[], None] | None = None, tick_s: float = 1.0) -> int:
        """Start the actors and wait until the study's runs are all done or failed; returns the runs they
        ended. Ctrl-C (or any error) stops them (:meth:`stop`) and raises; workers that keep failing raise
        :class:`RayWorkersFailed`."""
        ray = self.ray
        ended = 0
        try:
            for _ in range(self.workers):
                self._start()
            while self._calls:
                done, _ = ray.wait(list(self._calls), num_returns=1, timeout=tick_s)
                if on_tick:
                    on_tick()
                for call in done:
                    actor, where = self._calls.pop(call)
                    try:
                        ended += max(0, ray.get(call))
                        continue
                    except ray.exceptions.RayTaskError as err:  # the worker loop raised (e.g. the database)
                        log.error("a Ray worker failed: %s", str(err).strip().splitlines()[-1])
                    except ray.exceptions.RayError as err:  # its process died: RayActorError, ActorUnavailableError
                        log.warning("a Ray worker died (%s); its runs go back to the queue", type(err).__name__)
                    self._bury(actor, where)
                    self.failures += 1
                    if self.failures > MAX_RESTARTS * self.workers:
                        raise RayWorkersFailed(f"Ray workers died or failed {self.failures} times; "
                                               f"{self._open_runs()} runs are not finished (see the log)")
                    if self._work_left():
                        self._start()
                if not done and self._calls and not self._open_runs() and not self._placed():
                    # every run is over and no actor left is placed: those waiting for room are not needed. A
                    # placed one is let return (its queue is empty): under load the last runs' actor is still
                    # closing its work() when they are done, and its ended runs would go uncounted
                    break
        except BaseException:
            self.stop()
            raise
        finally:
            if on_tick:
                on_tick()
        for actor, _ in list(self._calls.values()):  # never placed, holding nothing
            ray.kill(actor)
        self._calls.clear()
        return ended

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """Ask every actor to checkpoint and give its runs back; kill those still busy after ``grace_s``, or at
        once on a second stop signal (KeyboardInterrupt here): their runs go back to the queue at once and
        resume from their last periodic checkpoint."""
        ray = self.ray
        log.warning("stopping: every Ray worker saves its runs' checkpoints at the end of its step and gives them "
                    "back (a second stop signal: stop at once)")
        for actor in self.actors:
            try:
                actor.stop.remote()
            except Exception:  # noqa: BLE001 - a dead actor has nothing to give back
                pass
        deadline = time.monotonic() + grace_s
        dead: set[str] = set()
        try:
            while self._calls and time.monotonic() < deadline:
                done, _ = ray.wait(list(self._calls), num_returns=len(self._calls), timeout=1.0)
                for call in done:
                    actor, where = self._calls.pop(call)
                    try:
                        ray.get(call)
                    except Exception:  # noqa: BLE001 - it died meanwhile: its runs must not wait for the lease
                        wid = self._worker_id(where)
                        if wid:
                            dead.add(wid)
        except KeyboardInterrupt:
            log.warning("stopping the Ray workers now: their runs resume from their last periodic checkpoint")
        for actor, where in list(self._calls.values()):
            wid = self._worker_id(where)
            log.warning("Ray worker %s did not stop: killing it (its runs resume from their last checkpoint)", wid)
            ray.kill(actor)
            if wid:
                dead.add(wid)
        self._calls.clear()
        if dead:
            time.sleep(1.0)  # ray.kill is asynchronous
            self._reap(dead)
