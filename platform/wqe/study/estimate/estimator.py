"""Estimating a study: read its work left, simulate the queue, pilot its pack shapes, extrapolate.

1. :func:`load.load_plan` reads the pending runs, the tuner streams and the pack size ``study run`` would use.
2. The queue is simulated once with every pack's length as a stand-in (steps x runs) to find the packs the
   queue forms and their *shapes* (:func:`model.shape_of`: packs of equal shape cost the same).
3. Shapes are piloted (:func:`pilot.pilot_pack`, ``pilot_seconds`` each), the heaviest shape of each *class*
   (equal pack key and size) first, then the others by weight (steps x runs of their packs), while the pilot
   has cost less than :func:`pilot_budget` of the estimate so far: :data:`BUDGET_SHARE` of the wall time,
   at least :data:`BUDGET_FLOOR` seconds. A shape not piloted stands in the mean of its class's piloted
   shapes, else of the piloted packs of its task scaled to its size (:func:`model.scaled`).
4. A worker process is started once to time its start (imports: seconds, the bulk of a tiny study): ``study
   run`` pays it once itself, then every worker it spawns pays it before its first pack.
5. The queue is simulated again with the measured lengths (a tuning study's packs depend on when its trials
   end), on ``workers`` workers: CPU-hours, wall time, peak memory and checkpoint disk come from that schedule.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from typing import Any, Callable, Hashable

from sqlalchemy.orm import Session

from wqe.envs import EnvError, allowed_modules, first_line, only_modules
from wqe.rl.config import MemberConfig, TrainConfig
from wqe.rl.replay import replay_bytes
from wqe.study.estimate import model as M  # noqa: N812
from wqe.study.estimate.load import EstimateError, StudyPlan, load_plan, task_dims

#: The share of a study's estimated wall time the pilot may take, and the seconds it may always take.
BUDGET_SHARE, BUDGET_FLOOR = 0.05, 10.0
MB = 1024 * 1024


def pilot_budget(wall_seconds: float) -> float:
    """Seconds the pilot may spend on a study estimated at ``wall_seconds``: 5% of it, at least 10 s."""
    return max(BUDGET_FLOOR, BUDGET_SHARE * wall_seconds)


class _Study:
    """A loaded study's packs: their runs, keys, shapes and plans, shared by the simulations."""

    def __init__(self, plan: StudyPlan) -> None:
        self.plan = plan
        self.keys: dict[int, Any] = {}
        self.runs: dict[int, M.QueuedRun] = {}
        self.signatures: dict[int, str] = {}
        self.dims: dict[str, tuple[int, int]] = {}
        self.configs: dict[int, TrainConfig] = {}

    def source(self) -> M.RunQueue:
        """A fresh queue of the study's work left (its streams copied: a simulation advances them)."""
        streams = [replace(s, in_flight=set(s.in_flight), queued=[]) for s in self.plan.streams]
        if streams:
            return M.TuningQueue(self.plan.runs, self.plan.pack, streams, self.keys, self.runs)
        return M.RunQueue(self.plan.runs, self.plan.pack, self.keys, self.runs)

    def config(self, run_id: int) -> TrainConfig:
        """A run's config, constructed once."""
        if run_id not in self.configs:
            self.configs[run_id] = TrainConfig(**self.runs[run_id].config)
        return self.configs[run_id]

    def key(self, pack: M.Pack) -> Any:
        """A pack's key (its first run's: its runs share it)."""
        from wqe.study import queue

        first = self.runs[pack[0]]
        if first.id not in self.keys:
            self.keys[first.id] = queue.mixable_key(first.config, first.members)
        return self.keys[first.id]

    def shape(self, pack: M.Pack) -> Hashable:
        """A pack's shape (:func:`model.shape_of`)."""
        return M.shape_of([self.runs[i] for i in pack], self.key(pack), self.signatures)

    def klass(self, pack: M.Pack) -> Hashable:
        """A pack's class: its key and its size."""
        return (self.key(pack), len(pack))

    def task(self, pack: M.Pack) -> tuple[int, int]:
        """The (observation, action) sizes of a pack's task."""
        cfg = self.config(pack[0])
        name = json.dumps([cfg.env, list(cfg.env_modules), cfg.env_options], sort_keys=True, default=str)
        if name not in self.dims:
            self.dims[name] = task_dims(self.plan.name, cfg)
        return self.dims[name]

    def pack_plan(self, pack: M.Pack) -> M.PackPlan:
        """What the extrapolation needs of a pack."""
        cfg, key = self.config(pack[0]), self.key(pack)
        return M.PackPlan(runs=len(pack), steps=cfg.steps, observation_steps=key.observation_steps,
                          test_interval=cfg.test_interval, test_steps=cfg.test_steps,
                          replay_rows=min(cfg.steps, key.memory_size), row_bytes=replay_bytes(1, *self.task(pack)))

    def weight(self, pack: M.Pack) -> float:
        """A pack's share of the work, before anything is measured: its steps times its runs."""
        return float(self.config(pack[0]).steps * len(pack))

    def trainer_inputs(self, pack: M.Pack) -> tuple[list[TrainConfig], list[list[MemberConfig]]]:
        """A pack's run configs and members, as a worker trains them."""
        return [self.config(i) for i in pack], [list(self.runs[i].members) for i in pack]


class _Measures:
    """The pilot's measures by shape, and what stands in for a shape it did not reach."""

    def __init__(self, study: _Study) -> None:
        self.study = study
        self.by_shape: dict[Hashable, M.PackMeasure] = {}
        self.classes: dict[Hashable, list[M.PackMeasure]] = {}
        self.tasks: dict[str, list[M.PackMeasure]] = {}

    def add(self, pack: M.Pack, m: M.PackMeasure) -> None:
        """Record the measure of a pack's shape."""
        self.by_shape[self.study.shape(pack)] = m
        self.classes.setdefault(self.study.klass(pack), []).append(m)
        self.tasks.setdefault(self.study.key(pack).shared, []).append(m)

    def of(self, pack: M.Pack) -> M.PackMeasure:
        """The measure of a pack: its shape's, else its class's mean, else its task's (scaled to its size)."""
        shape = self.study.shape(pack)
        if shape in self.by_shape:
            return self.by_shape[shape]
        same = self.classes.get(self.study.klass(pack))
        if same:
            return M.mean_measure(same)
        near = self.tasks.get(self.study.key(pack).shared) or [m for ms in self.tasks.values() for m in ms]
        return M.mean_measure([M.scaled(m, len(pack)) for m in near])

    def seconds(self, pack: M.Pack) -> float:
        """A pack's estimated seconds on one worker."""
        return M.pack_seconds(self.of(pack), self.study.pack_plan(pack))


def _order(study: _Study, packs: list[M.Pack]) -> list[M.Pack]:
    """One pack of each shape, in piloting order: each class's heaviest shape (classes by weight), then the
    remaining shapes by weight."""
    first: dict[Hashable, M.Pack] = {}
    weight: dict[Hashable, float] = {}
    class_weight: dict[Hashable, float] = {}
    for p in packs:
        s, c = study.shape(p), study.klass(p)
        first.setdefault(s, p)
        weight[s] = weight.get(s, 0.0) + study.weight(p)
        class_weight[c] = class_weight.get(c, 0.0) + study.weight(p)
    shapes = sorted(first, key=lambda s: -weight[s])
    leaders: dict[Hashable, Hashable] = {}
    for s in shapes:
        leaders.setdefault(study.klass(first[s]), s)
    heads = sorted(leaders.values(), key=lambda s: -class_weight[study.klass(first[s])])
    return [first[s] for s in heads] + [first[s] for s in shapes if s not in set(heads)]


def estimate_study(session_factory: Callable[[], Session], name: str, workers: int, device: str = "cpu",
                   pilot_seconds: float = 3.0, pack: int = 8, checkpoint_every: float | None = None,
                   progress: Callable[[str], None] | None = None) -> M.Estimate:
    """Estimate study ``name``'s work left on ``workers`` workers claiming packs of up to ``pack`` runs, its
    shapes piloted on ``device`` for ``pilot_seconds`` each; checkpoints every ``checkpoint_every`` seconds
    (None or 0: none). Writes nothing. QueueError for an unknown study, EstimateError (one line) for a study
    whose runs cannot be constructed here; ``progress`` hears one line per piloted shape."""
    from wqe.rl.trainer import resolve_device
    from wqe.study.estimate.pilot import machine, pilot_pack, worker_start_seconds

    try:
        resolve_device(device)
    except ValueError as err:
        raise EstimateError(str(err)) from None
    with only_modules(allowed_modules()):  # the database names the modules: as a worker, only allowed ones load
        with session_factory() as s:
            plan = load_plan(s, name, workers, pack)
            s.rollback()
        study = _Study(plan)
        packs = [slot.pack for slot in M.simulate(study.source(), workers, study.weight)]
        order = _order(study, packs)
        if progress is not None and packs:
            progress(f"estimating {sum(map(len, packs))} runs in {len(packs)} packs: piloting up to {len(order)} pack "
                     f"shapes, {pilot_seconds:g} s of training each")
        measures = _Measures(study)
        spent = 0.0
        for i, p in enumerate(order):
            if measures.by_shape:
                cpu = sum(measures.seconds(q) for q in packs)
                if spent + spent / i > pilot_budget(cpu / workers):
                    break
            cfgs, members = study.trainer_inputs(p)
            try:
                m = pilot_pack(cfgs, members, device, pilot_seconds, study.task(p))
            except (EnvError, ValueError, RuntimeError) as err:
                raise EstimateError(f"study {name!r}: a pack of runs {list(p)[:4]} cannot be trained here: "
                                    f"{first_line(err)}") from None
            measures.add(p, m)
            spent += m.pilot_s
            if progress is not None:
                progress(f"piloted a pack of {len(p)} runs ({cfgs[0].env}): {m.train_step_s * 1e3:.2f} ms per "
                         f"training step, {m.pilot_s:.1f} s")
        started = time.perf_counter()
        start = worker_start_seconds() if packs else 0.0
        spent += time.perf_counter() - started
        # the command starts, then its workers do: they claim their first packs after two starts
        slots = M.simulate(study.source(), workers, measures.seconds, 2 * start) if packs else []
    return _result(study, measures, slots, workers, checkpoint_every, spent, machine(device), start)


def _result(study: _Study, measures: _Measures, slots: list[M.Slot], workers: int, every: float | None,
            spent: float, where: M.Machine, start: float) -> M.Estimate:
    """The estimate from the final schedule (the command and every worker started: ``start`` CPU seconds each)."""
    durations = {s.pack: s.end - s.start for s in slots}
    checkpoints = bool(every and every > 0)

    def files(slot: M.Slot) -> tuple[float, float]:
        # A pack's checkpoint files exist from its first checkpoint to its end: each run's state at a full buffer.
        m, p = measures.of(slot.pack), study.pack_plan(slot.pack)
        if not checkpoints or m.state_bytes is None:
            return (0.0, 0.0)
        return (float(every), p.runs * (m.state_bytes + p.replay_rows * p.row_bytes))  # type: ignore[arg-type]

    def memory(slot: M.Slot) -> float:
        # The pilot's process less its buffer, the pack's buffers full, and while it checkpoints one run's rows
        # twice more (the state's copy of them and its serialized payload).
        m, p = measures.of(slot.pack), study.pack_plan(slot.pack)
        writes = checkpoints and m.state_bytes is not None and durations[slot.pack] > float(every or 0)
        return m.base_bytes + p.runs * p.replay_rows * p.row_bytes + (2 * p.replay_rows * p.row_bytes if writes else 0)

    return M.Estimate(cpu_hours=(sum(durations.values()) + (workers + 1) * start * bool(slots)) / 3600,
                      wall_seconds=M.makespan(slots),
                      peak_memory_mb=max((memory(s) for s in slots), default=0.0) / MB,
                      checkpoint_mb=M.peak_concurrent(slots, files) / MB, workers=workers, pack=study.plan.pack,
                      runs=sum(len(s.pack) for s in slots), packs=len(slots), shapes=len({study.shape(s.pack)
                                                                                          for s in slots}),
                      piloted=len(measures.by_shape), pilot_seconds=spent,
                      longest_pack_s=max(durations.values(), default=0.0), machine=where, worker_start_s=start)
