"""The estimate's pilot: one short lockstep pack of a study's own runs, timed on this machine, storing nothing.

A pack shape is piloted in two trainer calls (``wqe.rl.trainer.train_runs``, no callback that stores, no
checkpoint file):

1. A test call: the pack's runs for 3 steps with a test every 2 steps and 10 random steps first; it stops
   after step 2 (the :class:`~wqe.rl.trainer.Checkpointing` stop hook, asked after every step). Step 2's
   time less one random step is a test event: every run's greedy test episode in lockstep. The stop also
   captures every run's checkpoint state in memory (never written): its size less its replay rows is what
   a checkpoint costs besides the buffer. It goes first, so that the timed call finds torch warmed up.
2. A timed call: the runs' own configs, their test episodes off (the test call measured them), their
   observation phase cut to :data:`PILOT_OBSERVATION` random steps (the rest of it is timed per step; the
   updates do not depend on its length), for ``seconds`` of steps past the start. The same stop hook stamps
   every step's end: the first stamp less the call's start is the startup (building the pack, its step-0
   tests, the reset), later steps are observation or training steps by their number. The resident memory
   is sampled there too.
"""

from __future__ import annotations

import io
import logging
import os
import platform
import resource
import sys
import time
from typing import Any, Callable, Sequence

import torch

from wqe.envs import resolve_env
from wqe.rl.config import MemberConfig, TrainConfig
from wqe.rl.records import Callback, EpisodeRecord
from wqe.rl.replay import ReplayBuffer, replay_bytes
from wqe.rl.trainer import Checkpointing, train_runs
from wqe.study.estimate.model import Machine, PackMeasure

#: Random steps the timed call starts with (the study's own observation phase is timed per step, not run).
PILOT_OBSERVATION = 200
#: Training steps the timed call runs at least, however slow they are (and at most three times its seconds).
MIN_TRAIN_STEPS = 5
#: Seconds between samples of the resident memory.
RSS_EVERY_S = 0.2


def cpu_model() -> str:
    """This machine's CPU model, as the kernel names it (``/proc/cpuinfo``), else as Python's platform does."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.split(":")[0].strip() in ("model name", "Model", "Hardware"):
                    return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def machine(device: str) -> Machine:
    """This machine: CPU model, torch's CPU capability (``AVX2``, ``AVX512``...) and the device (with a GPU's
    name)."""
    dev = device
    if device.startswith("cuda") and torch.cuda.is_available():
        dev = f"{device} ({torch.cuda.get_device_name(torch.device(device))})"
    return Machine(cpu_model(), str(torch.backends.cpu.get_cpu_capability()), dev)


def rss_bytes() -> int:
    """This process's resident memory now (Linux), else its peak so far."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak if sys.platform == "darwin" else peak * 1024)


def pilot_clock(device: str, vector_env: str) -> Callable[[], float]:
    """What the pilot times with: this process's CPU time when it does all the work (the CPU, its tasks stepped
    in this process), so that other work on a shared machine does not inflate the estimate of a worker that has
    its core to itself; else the wall clock (a GPU's work, tasks stepped in subprocesses)."""
    return time.process_time if device == "cpu" and vector_env == "sync" else time.perf_counter


class _Stamps:
    """The stop hook of a pilot call: the end of every step, the memory now and then, and when to stop."""

    def __init__(self, clock: Callable[[], float], stop_at: int | None = None, seconds: float | None = None,
                 min_steps: int = 0) -> None:
        self.clock = clock
        self.times: list[float] = []
        self.stop_at, self.seconds, self.min_steps = stop_at, seconds, min_steps
        self.rss = rss_bytes()
        self.last_rss = 0.0
        self.stopped = False

    def __call__(self) -> bool:
        now = self.clock()
        self.times.append(now)
        if now - self.last_rss >= RSS_EVERY_S:
            self.rss, self.last_rss = max(self.rss, rss_bytes()), now
        n = len(self.times)
        if self.stop_at is not None:
            self.stopped = n >= self.stop_at
        elif self.seconds is not None:
            spent = now - self.times[0]
            self.stopped = (spent >= self.seconds and n > self.min_steps) or spent >= 3 * self.seconds
        return self.stopped


class _Episodes(Callback):
    """Collects a run's training episodes (their lengths tell the test schedule in episodes)."""

    def __init__(self) -> None:
        self.ends: list[int] = []

    def on_episode(self, rec: EpisodeRecord) -> None:
        self.ends.append(rec.step)


def _call(cfgs: list[TrainConfig], members: list[list[MemberConfig]], device: str, plan: Checkpointing,
          callbacks: list[Any] | None = None) -> None:
    """Train until the pilot's stop hook stops the pack (KeyboardInterrupt then is its own) or it ends."""
    try:
        train_runs(cfgs, members, device=device, callbacks=callbacks, checkpointing=plan)
    except KeyboardInterrupt:
        if not plan.stop.stopped:  # type: ignore[union-attr]  # a real Ctrl-C
            raise


def _state_bytes(state: dict[str, Any]) -> int:
    """A captured run state's size as a checkpoint payload (``torch.save``), less its replay rows."""
    buf = io.BytesIO()
    torch.save(state, buf)
    rows = sum(t.element_size() * t.nelement() for k, t in state["replay"].items() if k in ReplayBuffer.FIELDS)
    return buf.getbuffer().nbytes - rows


def pilot_pack(cfgs: Sequence[TrainConfig], members: Sequence[Sequence[MemberConfig]], device: str = "cpu",
               seconds: float = 3.0, dims: tuple[int, int] = (1, 1)) -> PackMeasure:
    """Time one pack of these runs (their configs and members, as the queue would pack them) for about
    ``seconds`` seconds of steps, storing nothing; ``dims``: the task's (observation, action) sizes."""
    trainer_log = logging.getLogger("wqe.rl.trainer")
    level = trainer_log.level
    trainer_log.setLevel(logging.ERROR)  # "checkpoints are off for this pack" is what the pilot finds out itself
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as a worker process trains
    try:
        return _pilot(list(cfgs), [list(m) for m in members], device, seconds, dims)
    finally:
        torch.set_num_threads(threads)
        trainer_log.setLevel(level)


def _pilot(cfgs: list[TrainConfig], members: list[list[MemberConfig]], device: str, seconds: float,
           dims: tuple[int, int]) -> PackMeasure:
    clock = pilot_clock(device, cfgs[0].vector_env)
    started = time.perf_counter()
    runs = len(cfgs)
    # 1. the test call: one test event timed, the checkpoint states sized
    tests = [c.model_copy(update={"steps": 3, "test_steps": 2}) for c in cfgs]
    few = [[m.model_copy(update={"observation_steps": 10}) for m in ms] for ms in members]
    states: list[int] = []
    hook = _Stamps(clock, stop_at=2)
    _call(tests, few, device, Checkpointing(save=lambda i, st: states.append(_state_bytes(st)), every_s=float("inf"),
                                            stop=hook))
    test_event = hook.times[1] - hook.times[0] if len(hook.times) >= 2 else 0.0
    # 2. the timed call
    obs = max(m.observation_steps for m in members[0])
    pilot_obs = min(obs, PILOT_OBSERVATION)
    timed = [c.model_copy(update={"test_interval": 10**9, "test_steps": None}) for c in cfgs]
    cut = [[m.model_copy(update={"observation_steps": min(m.observation_steps, pilot_obs)}) for m in ms]
           for ms in members]
    episodes = [_Episodes() for _ in cfgs]
    hook = _Stamps(clock, seconds=seconds, min_steps=pilot_obs + MIN_TRAIN_STEPS)
    t0 = clock()
    _call(timed, cut, device, Checkpointing(every_s=float("inf"), stop=hook), episodes)
    ends = list(hook.times)
    if not hook.stopped:  # it trained to its last step (the hook is not asked after it): the call's end is its end
        ends.append(clock())
    stamps = [t0, *ends]
    # stamps[k] is the end of step k (step 0: the call's start); step 1 carries the startup.
    steps = [stamps[k] - stamps[k - 1] for k in range(2, len(stamps))]  # steps 2, 3, ...
    obs_steps = [d for k, d in enumerate(steps, start=2) if k < pilot_obs]
    train = [d for k, d in enumerate(steps, start=2) if k >= pilot_obs]
    train = train[len(train) // 10:] or train  # the first updates warm the allocator up
    obs_step = sum(obs_steps) / len(obs_steps) if obs_steps else 0.0
    train_step = sum(train) / len(train) if train else obs_step
    first_step = train_step if pilot_obs <= 1 else obs_step
    startup = max(0.0, stamps[1] - stamps[0] - first_step)
    lengths = [b - a for e in episodes for a, b in zip([0, *e.ends], e.ends)]
    limit = cfgs[0].env_options.get("max_episode_steps") or resolve_env(cfgs[0].env, cfgs[0].env_modules).episode_steps
    episode_steps = sum(lengths) / len(lengths) if lengths else float(limit or cfgs[0].steps)
    filled = min(len(ends), max(m.memory_size for m in members[0]))
    base = hook.rss - replay_bytes(filled, *dims, runs=runs)
    return PackMeasure(runs=runs, startup_s=startup, obs_step_s=obs_step, train_step_s=train_step,
                       test_episode_s=max(0.0, test_event - obs_step) / runs, episode_steps=episode_steps,
                       base_bytes=max(0, base), state_bytes=max(states) if len(states) == runs else None,
                       pilot_s=time.perf_counter() - started)
