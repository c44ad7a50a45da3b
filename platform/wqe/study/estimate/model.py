"""The estimate's arithmetic: a pilot's measurements extrapolated to whole packs, and the queue on N workers.

Nothing here times, trains or reads the store: :mod:`.pilot` measures, :mod:`.load` reads the study, and these
pure functions turn both into CPU-hours, wall time, peak memory and checkpoint disk.

- A pack of R runs of ``steps`` training steps costs (:func:`pack_seconds`)
  ``startup + min(steps, obs) * obs_step + (steps - obs) * train_step + R * tests * test_episode``: building
  it with its step-0 test, its observation phase (random actions, no updates: cheap), its training phase
  (acting, stepping, storing and every update due: what dominates), and its test episodes after step 0
  (:func:`tests_per_run`: per ``test_steps`` steps, or per ``test_interval`` training episodes of the
  measured mean length).
- The queue (:class:`RunQueue`) forms packs with the queue's own rule (:func:`wqe.study.queue.pack_mates`):
  the oldest pending run, then its ensemble's packable runs, then other DDPG ensembles' runs of the same pack
  key. A tuning study's streams (:class:`TuningQueue`) queue their next batch when a batch has ended and their
  retrains when the budget has, as the workers' tuner advance does.
- :func:`simulate` hands the packs to N workers in the order the queue does: whichever worker is free first
  claims the next pack, so the longest packs' tail counts in the wall time.
"""

from __future__ import annotations

import heapq
import json
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Hashable, Iterable, Protocol, Sequence

from wqe.study import queue

#: One pack as the simulation hands it out: the ids of its runs, oldest first.
Pack = tuple[int, ...]


@dataclass(frozen=True)
class PackMeasure:
    """What the pilot measured of one pack shape (a pack of ``runs`` runs): seconds and bytes."""

    runs: int
    startup_s: float  # building the pack, its step-0 test episodes and the envs' reset
    obs_step_s: float  # one step of the observation phase (random actions, no updates)
    train_step_s: float  # one step past it: acting, stepping, storing and the updates due
    test_episode_s: float  # one run's greedy test episode (the pack's runs test in lockstep: an event / runs)
    episode_steps: float  # the mean training episode length the pilot saw (the time limit if none ended)
    base_bytes: int  # the pilot process's peak resident memory, less the replay rows the pilot filled
    state_bytes: int | None  # one run's checkpoint less its replay rows; None: the task cannot checkpoint
    pilot_s: float = 0.0  # what piloting this shape cost


@dataclass(frozen=True)
class PackPlan:
    """What the extrapolation needs of one pack besides its measure: its length, tests and replay rows."""

    runs: int
    steps: int
    observation_steps: int
    test_interval: int
    test_steps: int | None
    replay_rows: int  # the rows each run's buffer fills: min(steps, memory size)
    row_bytes: int  # one transition of one run (``wqe.rl.replay.replay_bytes``)


def tests_per_run(steps: int, test_interval: int, test_steps: int | None, episode_steps: float) -> int:
    """Test episodes a run has after its step-0 test: one per ``test_steps`` steps, else one per
    ``test_interval`` training episodes of ``episode_steps`` steps (the trainer's schedule)."""
    if test_steps is not None:
        return steps // test_steps
    episodes = int(steps // max(1.0, episode_steps))
    return episodes // test_interval


def pack_seconds(m: PackMeasure, p: PackPlan) -> float:
    """One pack's seconds on one worker: startup, observation phase, training phase and test episodes."""
    obs = min(p.steps, p.observation_steps)
    tests = p.runs * tests_per_run(p.steps, p.test_interval, p.test_steps, m.episode_steps)
    return m.startup_s + obs * m.obs_step_s + (p.steps - obs) * m.train_step_s + tests * m.test_episode_s


def scaled(m: PackMeasure, runs: int) -> PackMeasure:
    """A measure of ``m.runs`` runs stood in for a pack of ``runs`` (a shape the pilot did not reach): its
    per-step and startup costs scaled by ``runs / m.runs`` (an overestimate for more runs, since a lockstep
    pack shares its per-step overhead)."""
    f = runs / m.runs
    return replace(m, runs=runs, startup_s=m.startup_s * f, obs_step_s=m.obs_step_s * f,
                   train_step_s=m.train_step_s * f, pilot_s=0.0)


def mean_measure(ms: Sequence[PackMeasure]) -> PackMeasure:
    """The mean of measures of packs of equal size (for the shapes of a class the pilot did not reach)."""
    if len({m.runs for m in ms}) != 1:
        raise ValueError("mean_measure needs measures of packs of one size")
    n = len(ms)
    states = [m.state_bytes for m in ms]
    return PackMeasure(ms[0].runs, sum(m.startup_s for m in ms) / n, sum(m.obs_step_s for m in ms) / n,
                       sum(m.train_step_s for m in ms) / n, sum(m.test_episode_s for m in ms) / n,
                       sum(m.episode_steps for m in ms) / n, max(m.base_bytes for m in ms),
                       None if None in states else max(states))  # type: ignore[type-var]


# ------------------------------------------------------------------------------------------- the queue
@dataclass(frozen=True)
class QueuedRun:
    """A run as the queue sees it: its id (queue order), ensemble, run config and members (``MemberConfig``s)."""

    id: int
    ensemble_id: int
    config: dict[str, Any]
    members: tuple[Any, ...]


class PackSource(Protocol):
    """What :func:`simulate` takes packs from."""

    def next_pack(self) -> Pack | None:
        """The next pack a worker claims, or None if nothing is pending now."""

    def finish(self, pack: Pack) -> None:
        """A pack's runs have ended (a tuning study's streams may queue runs now)."""


class FixedPacks:
    """Packs handed out in a given order (the simulation of packs already formed)."""

    def __init__(self, packs: Iterable[Pack]) -> None:
        self.packs = list(packs)

    def next_pack(self) -> Pack | None:
        """The next pack in order."""
        return self.packs.pop(0) if self.packs else None

    def finish(self, pack: Pack) -> None:
        """Nothing follows from a pack's end."""


class RunQueue:
    """The study's pending runs, claimed in packs of ``size`` by the queue's rule (:func:`queue.pack_mates`),
    oldest (first queued) first. ``keys`` (run id -> pack key) and ``known`` (run id -> run: every run ever
    queued) may be shared by several simulations of one study: a run's id names it in all of them."""

    def __init__(self, runs: Iterable[QueuedRun], size: int, keys: dict[int, Any] | None = None,
                 known: dict[int, QueuedRun] | None = None) -> None:
        self.size = size
        self.runs: dict[int, QueuedRun] = {}  # pending
        self.order: list[int] = []  # every id ever queued, in queue order; taken ones are skipped
        self.by_ensemble: dict[int, list[int]] = {}
        self.head: dict[Any, int] = {}  # where the scans of self.order and of each ensemble's list start
        self.keys = {} if keys is None else keys
        self.known = {} if known is None else known
        for r in sorted(runs, key=lambda r: r.id):
            self.add(r)

    def add(self, run: QueuedRun) -> None:
        """Queue a run (after every run queued so far, as the database's ids are)."""
        if run.id in self.known and self.known[run.id] is not run and self.known[run.id] != run:
            raise ValueError(f"two runs with id {run.id}")
        self.known[run.id] = run
        self.runs[run.id] = run
        self.order.append(run.id)
        self.by_ensemble.setdefault(run.ensemble_id, []).append(run.id)

    def pending(self) -> bool:
        """Whether a run is pending."""
        return bool(self.runs)

    def _scan(self, ids: list[int], where: Any) -> Iterable[int]:
        # The pending ids of ``ids`` in order, moving the scan's start past those taken.
        i = self.head.get(where, 0)
        while i < len(ids) and ids[i] not in self.runs:
            i += 1
        self.head[where] = i
        for j in range(i, len(ids)):
            if ids[j] in self.runs:
                yield ids[j]

    def _row(self, run_id: int) -> dict[str, Any]:
        r = self.runs[run_id]
        return {"id": r.id, "ensemble_id": r.ensemble_id, "config": r.config}

    def key(self, row: dict[str, Any]) -> Any:
        """A run's :func:`queue.mixable_key` (computed once per run)."""
        if row["id"] not in self.keys:
            self.keys[row["id"]] = queue.mixable_key(row["config"], self.known[row["id"]].members)
        return self.keys[row["id"]]

    def next_pack(self) -> Pack | None:
        """Claim the next pack as ``claim_pack`` would: the same candidates, the same rule."""
        if not self.runs:
            return None
        first = next(iter(self._scan(self.order, None)))
        ens = self.runs[first].ensemble_id
        limit = queue.candidates(self.size)

        def take(ids: Iterable[int], n: int, skip: Callable[[int], bool]) -> list[dict[str, Any]]:
            out: list[dict[str, Any]] = []
            for i in ids:
                if len(out) == n:
                    break
                if not skip(i):
                    out.append(self._row(i))
            return out

        same = take(self._scan(self.by_ensemble[ens], ens), limit, lambda i: i == first) if self.size > 1 else []
        others = lambda: take(self._scan(self.order, None), limit, lambda i: self.runs[i].ensemble_id == ens)  # noqa: E731
        ids = queue.pack_mates(self._row(first), same, others, self.size, self.key)
        for i in ids:
            del self.runs[i]
        return tuple(ids)

    def finish(self, pack: Pack) -> None:
        """Nothing follows from a pack's end in a study whose runs are all queued up front."""


@dataclass
class Stream:
    """A tuner stream as the simulation advances it: its budget, batch size, trials asked so far, the ids of
    its trials in flight, and how to make its next trial and its retrains (representative runs, see
    ``wqe.study.estimate.load``)."""

    trials: int
    parallel: int
    retrain: int
    asked: int
    in_flight: set[int]
    finished: bool
    new_trial: Callable[[int], QueuedRun]  # trial number -> the trial's run (its id the same in every simulation)
    new_retrain: Callable[[int], QueuedRun]  # retrain number -> the retrain's run
    queued: list[int] = field(default_factory=list)


class TuningQueue(RunQueue):
    """A tuning study's queue: its pending runs, and its streams, which queue the next batch of trials once
    their batch has ended and their retrains once every trial has (``wqe.study.tuning.streams``' advance;
    a pruner's early stops are not foreseen: every trial counts in full)."""

    def __init__(self, runs: Iterable[QueuedRun], size: int, streams: Sequence[Stream],
                 keys: dict[int, Any] | None = None, known: dict[int, QueuedRun] | None = None) -> None:
        super().__init__(runs, size, keys, known)
        self.streams = list(streams)
        self.advance()  # ``study run`` advances the tuners before its workers start

    def _queue(self, run: QueuedRun) -> int:
        self.add(run)
        return run.id

    def advance(self) -> None:
        """Every stream with no trial in flight asks its next batch, or queues its retrains and finishes."""
        for s in self.streams:
            if s.in_flight or s.finished:
                continue
            if s.asked < s.trials:
                n = min(s.parallel - s.asked % s.parallel, s.trials - s.asked)
                for _ in range(n):
                    s.in_flight.add(self._queue(s.new_trial(s.asked)))
                    s.asked += 1
            else:
                s.queued += [self._queue(s.new_retrain(r)) for r in range(s.retrain)]
                s.finished = True

    def finish(self, pack: Pack) -> None:
        """The pack's trials are told; the streams advance (as the worker that trained it does)."""
        ended = set(pack)
        for s in self.streams:
            s.in_flight -= ended
        self.advance()


# ------------------------------------------------------------------------------------------ N workers
@dataclass(frozen=True)
class Slot:
    """One pack's place in the schedule: which worker trains it, from when to when."""

    pack: Pack
    worker: int
    start: float
    end: float


def simulate(source: PackSource, workers: int, duration: Callable[[Pack], float], start: float = 0.0) -> list[Slot]:
    """The packs of ``source`` on ``workers`` workers that are ready at ``start`` (a worker process's start):
    each free worker claims the next pack (the worker that finished first claims first; after a pack ends,
    its worker claims, then the idle ones in turn), as the queue hands them out. Returns every pack's slot,
    in claim order."""
    if workers < 1:
        raise ValueError("at least one worker")
    slots: list[Slot] = []
    running: list[tuple[float, int, Pack]] = []
    idle: list[int] = []

    def claim(w: int, now: float) -> None:
        pack = source.next_pack()
        if pack is None:
            idle.append(w)
            return
        end = now + duration(pack)
        slots.append(Slot(pack, w, now, end))
        heapq.heappush(running, (end, w, pack))

    for w in range(workers):
        claim(w, start)
    while running:
        now, w, pack = heapq.heappop(running)
        source.finish(pack)
        waiting, idle[:] = sorted(idle), []
        for i in [w, *waiting]:
            claim(i, now)
    return slots


def makespan(slots: Sequence[Slot]) -> float:
    """When the last pack ends."""
    return max((s.end for s in slots), default=0.0)


def greedy_makespan(durations: Sequence[float], workers: int) -> float:
    """The wall time of packs of ``durations`` (in queue order) on ``workers`` workers (:func:`simulate`)."""
    packs = [(i,) for i in range(len(durations))]
    return makespan(simulate(FixedPacks(packs), workers, lambda p: durations[p[0]]))


def peak_concurrent(slots: Sequence[Slot], amount: Callable[[Slot], tuple[float, float]]) -> float:
    """The most of something held at once: ``amount(slot)`` is (from when after its start, how much) a pack
    holds until it ends (its checkpoint files, written once it has trained ``from`` seconds)."""
    events: list[tuple[float, int, float]] = []
    for s in slots:
        after, size = amount(s)
        if size > 0 and s.start + after < s.end:
            events += [(s.start + after, 1, size), (s.end, 0, -size)]  # at a tie, an end comes first
    held = peak = 0.0
    for _, _, delta in sorted(events):
        held += delta
        peak = max(peak, held)
    return peak


# ----------------------------------------------------------------------------------------- shapes
def member_signature(members: Sequence[Any]) -> str:
    """Members as the pilot tells them apart: every hyperparameter but the label and role."""
    return json.dumps([{k: v for k, v in m.model_dump(mode="json").items() if k not in ("label", "role")}
                       for m in members], sort_keys=True)


def shape_of(runs: Sequence[QueuedRun], key: Any, signatures: dict[int, str]) -> Hashable:
    """What makes two packs cost the same: their pack key's shared config, observation phase and replay size,
    and the multiset of their runs' members and modes (online acts with every member, alternate with one; the
    aggregation changes nothing of the work: every run's W update runs in every round). ``signatures``:
    :func:`member_signature` per ensemble, filled as needed."""
    for r in runs:
        if r.ensemble_id not in signatures:
            signatures[r.ensemble_id] = member_signature(r.members)
    return (key.shared, key.observation_steps, key.memory_size,
            tuple(sorted((signatures[r.ensemble_id], r.config.get("mode", "online")) for r in runs)))


# ------------------------------------------------------------------------------------------ the result
@dataclass(frozen=True)
class Machine:
    """Where an estimate was measured: the CPU model, torch's CPU capability and the device."""

    cpu_model: str
    cpu_capability: str
    device: str

    def __str__(self) -> str:
        return f"{self.cpu_model} ({self.cpu_capability}), {self.device}"


@dataclass(frozen=True)
class Estimate:
    """A study's estimate on one machine, for ``workers`` workers taking packs of up to ``pack`` runs."""

    cpu_hours: float
    wall_seconds: float
    peak_memory_mb: float
    checkpoint_mb: float
    workers: int
    pack: int
    runs: int
    packs: int
    shapes: int
    piloted: int
    pilot_seconds: float
    longest_pack_s: float
    machine: Machine
    worker_start_s: float = 0.0  # CPU seconds a process takes to start (the command's, then each worker's)

    def as_json(self) -> dict[str, Any]:
        """The four numbers the issue names, and the machine they were measured on."""
        return {"cpu_hours": self.cpu_hours, "wall_seconds": self.wall_seconds,
                "peak_memory_mb": self.peak_memory_mb, "checkpoint_mb": self.checkpoint_mb, "machine": str(self.machine)}

    def summary(self) -> str:
        """The one-line summary ``study create`` prints."""
        return (f"estimate: {self.cpu_hours:.3g} CPU-hours, {duration_text(self.wall_seconds)} on {self.workers} "
                f"workers, {self.peak_memory_mb:.0f} MB per worker, {self.checkpoint_mb:.0f} MB of checkpoints "
                f"(piloted {self.piloted} of {self.shapes} pack shapes in {self.pilot_seconds:.0f} s on "
                f"{self.machine})")


def duration_text(seconds: float) -> str:
    """Seconds as a person reads them: 45 s, 12.5 min, 3.2 h, 4.1 days."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.1f} min"
    if seconds < 3 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"
