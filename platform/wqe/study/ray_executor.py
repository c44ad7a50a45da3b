"""Running a study's workers as Ray actors (the optional ``ray`` extra): ``study run NAME --executor ray``.

Ray places the workers (one CPU each by default, a fraction of a GPU with ``gpus_per_worker``) on a cluster
that already exists (``address``: ``auto``, ``ray://host:port``) or on a local one it starts. Each actor runs
the ordinary worker loop (:func:`wqe.study.worker.work`): it claims packs from the same database queue, with
the same leases, heartbeats, reaper and checkpoints as a ``platform worker`` anywhere, so Ray workers, plain
workers and ``study run`` can share one study safely. The database stays the single source of truth.

Failures: when an actor dies (its process crashed, its node went away, ``ray.kill``), Ray tells the driver
(the pending call fails), which hands the dead worker's runs back to the queue at once (it knows that process
is gone, wherever it ran) and starts a new actor while runs are pending, up to ``MAX_RESTARTS`` per worker.
Ray's own actor restarts (``max_restarts``) are not used: calls to an actor Ray was restarting after its
process was killed hung here (Ray 2.61), while a new actor starts in seconds. A run is never trained twice at once: the dead process trains nothing, and a claim is a
conditional update only one worker wins. Stopping (Ctrl-C in the driver): each actor is asked to
checkpoint its pack at the end of the current step and give its runs back; after ``STOP_GRACE_S`` the rest
are killed (their runs come back from their last periodic checkpoint).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any, Callable

from wqe.study import queue
from wqe.study.worker import CheckpointSettings, _in_session, with_retry

#: Dead or failed workers the driver replaces, per worker asked for, before it gives up.
MAX_RESTARTS = 3
#: Seconds the driver waits for stopped actors to checkpoint and give their runs back before killing them.
STOP_GRACE_S = 60.0
log = logging.getLogger(__name__)


class RayMissing(RuntimeError):
    """Ray is not installed; the message says how to get it (one line)."""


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
        """This actor's worker id in the queue (``host:pid``) and its Ray node."""
        import ray

        return queue.worker_id(), ray.get_runtime_context().get_node_id()

    def work(self, url: str, study_ids: list[int] | None, device: str, pack: int,
             checkpoints: CheckpointSettings | None) -> int:
        """The worker loop until the queue is empty (or :meth:`stop`); returns the runs it ended."""
        from wqe.study.worker import work

        level = os.environ.get("WQE_LOG_LEVEL")
        if level:
            from wqe.cli import configure_logging

            configure_logging(level)
        self._stop.clear()
        try:
            return work(url, study_ids, device=device, pack=pack, checkpoints=checkpoints, stop=self._stop)
        except KeyboardInterrupt:
            return -1  # stopped: its runs went back to the queue, checkpointed

    def stop(self) -> None:
        """Ask the running :meth:`work` to checkpoint its pack, give its runs back and return."""
        self._stop.set()


class RayExecutor:
    """A study's workers as Ray actors: start them, watch them, replace the dead, stop them."""

    def __init__(self, url: str, study_ids: list[int] | None, workers: int | None = None, address: str | None = None,
                 gpus_per_worker: float = 0.0, cpus_per_worker: float = 1.0, device: str = "cpu", pack: int = 1,
                 checkpoints: CheckpointSettings | None = None, init_kwargs: dict[str, Any] | None = None) -> None:
        ray = _ray()
        if gpus_per_worker < 0 or cpus_per_worker <= 0:
            raise ValueError("--gpus-per-worker must be 0 or more, and a worker needs a positive number of CPUs")
        self.ray = ray
        self.owns_ray = not ray.is_initialized()  # a local cluster this executor started, or a connection
        if self.owns_ray:
            kwargs = {"include_dashboard": False, "log_to_driver": True, **(init_kwargs or {})}
            if address:
                kwargs["address"] = address
            ray.init(**kwargs)
        self.url, self.study_ids, self.pack, self.checkpoints = url, study_ids, pack, checkpoints
        self.device = "cuda" if gpus_per_worker > 0 and device == "cpu" else device
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1) // cpus_per_worker))
        self.workers = workers
        env = {k: v for k, v in os.environ.items() if k.startswith("WQE_")}  # lease, log level, checkpoint folder
        self.actor_class = ray.remote(RayWorker).options(
            num_cpus=cpus_per_worker, num_gpus=gpus_per_worker, max_restarts=0, max_task_retries=0,
            max_concurrency=2, runtime_env={"env_vars": env} if env else None)
        self.actors: list[Any] = []
        self.failures = 0
        self._calls: dict[Any, tuple[Any, str | None]] = {}  # pending work() call -> (actor, its worker id)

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

    def _start(self, actor: Any | None = None) -> None:
        actor = actor or self.actor_class.remote()
        if actor not in self.actors:
            self.actors.append(actor)
        try:
            wid = self.ray.get(actor.where.remote(), timeout=300)[0]
        except Exception as err:  # noqa: BLE001 - an actor that cannot start: the loop below replaces it
            log.warning("a Ray worker did not start: %s", str(err).splitlines()[0] if str(err) else type(err).__name__)
            wid = None
        call = actor.work.remote(self.url, self.study_ids, self.device, self.pack, self.checkpoints)
        self._calls[call] = (actor, wid)
        log.info("Ray worker %s started", wid)

    def _pending(self) -> int:
        from wqe.store.engine import make_engine, sessions

        factory = sessions(make_engine(self.url))
        return with_retry(lambda: _in_session(factory, queue.pending_count, self.study_ids), "counting pending runs")

    def _reap(self, dead: set[str]) -> None:
        from wqe.store.engine import make_engine, sessions

        factory = sessions(make_engine(self.url))
        with_retry(lambda: _in_session(factory, queue.reap, queue.MAX_ATTEMPTS, None, dead), "reaping dead workers")

    def run(self, on_tick: Callable[[], None] | None = None, tick_s: float = 1.0) -> int:
        """Start the actors and wait until the queue is drained; returns the runs they ended. Ctrl-C stops
        them (:meth:`stop`) and raises KeyboardInterrupt."""
        ray = self.ray
        for _ in range(self.workers):
            self._start()
        ended = 0
        try:
            while self._calls:
                done, _ = ray.wait(list(self._calls), num_returns=1, timeout=tick_s)
                if on_tick:
                    on_tick()
                for call in done:
                    actor, wid = self._calls.pop(call)
                    try:
                        ended += max(0, ray.get(call))
                        continue
                    except ray.exceptions.RayTaskError as err:  # the worker loop raised (e.g. the database)
                        log.error("Ray worker %s failed: %s", wid, str(err).strip().splitlines()[-1])
                    except ray.exceptions.RayError as err:  # its process died: RayActorError, ActorUnavailableError
                        reason = str(err).splitlines()[0] if str(err) else "its process died"
                        log.warning("Ray worker %s died (%s: %s); its runs go back to the queue", wid,
                                    type(err).__name__, reason[:200])
                    self._reap({wid} if wid else set())
                    self.failures += 1
                    if self.failures > MAX_RESTARTS * self.workers:
                        log.error("Ray workers failed %d times: not starting any more", self.failures)
                    elif self._pending():
                        self._restart(actor)
        except KeyboardInterrupt:
            self.stop()
            raise
        finally:
            if on_tick:
                on_tick()
        return ended

    def _restart(self, actor: Any) -> None:
        # A dead actor is replaced by a new one; one whose loop failed is killed and replaced too.
        try:
            self.ray.kill(actor)
        except Exception:  # noqa: BLE001 - already gone
            pass
        self.actors.remove(actor)
        self._start()

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """Ask every actor to checkpoint and give its runs back; kill those still busy after ``grace_s``."""
        ray = self.ray
        for actor in self.actors:
            try:
                actor.stop.remote()
            except Exception:  # noqa: BLE001 - a dead actor has nothing to give back
                pass
        deadline = time.monotonic() + grace_s
        while self._calls and time.monotonic() < deadline:
            done, _ = ray.wait(list(self._calls), num_returns=len(self._calls), timeout=1.0)
            for call in done:
                self._calls.pop(call, None)
        for actor, wid in list(self._calls.values()):
            log.warning("Ray worker %s did not stop in %.0f s: killing it (its runs resume from their last "
                        "checkpoint)", wid, grace_s)
            ray.kill(actor)
        dead = {wid for _, wid in self._calls.values() if wid}
        self._calls.clear()
        if dead:
            self._reap(dead)

