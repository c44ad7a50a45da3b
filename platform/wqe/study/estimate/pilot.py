"""The estimate's pilot: one short lockstep pack of a study's own runs, timed on this machine, storing nothing.

A pack shape is piloted in one trainer call (``wqe.rl.trainer.train_runs``, no callback that stores, no
checkpoint file): the pack's runs with their own configs and members, their test episodes after step 0 off,
their observation phase cut to :data:`PILOT_OBSERVATION` random steps (its length does not change what a step
costs), for ``seconds`` of steps. The :class:`~wqe.rl.trainer.Checkpointing` stop hook, asked after every step,
stamps each step's end and samples the resident memory:

- the first stamp less the call's start is the startup: building the pack, every run's step-0 test episode (in
  lockstep, as later tests are: its share per run is what a test episode costs) and the reset;
- later steps are observation or training steps by their number (the first tenth of the training steps is left
  out: the allocator warms up there);
- the stop (after ``seconds``, or at the pack's last step) makes the trainer capture every run's checkpoint
  state, which the pilot sizes in memory (``torch.save`` into a buffer, never written): less its replay rows,
  that is what a run's checkpoint costs besides its buffer.
"""

from __future__ import annotations

import io
import logging
import os
import platform
import resource
import subprocess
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

#: Random steps the pilot starts with (the study's own observation phase is timed per step, not run).
PILOT_OBSERVATION = 200
#: Training steps the pilot runs at least, however slow they are (and for at most three times its seconds).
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


#: What a spawned worker process imports before it claims its first pack (``wqe.study.pool``).
WORKER_IMPORTS = "import torch, wqe.rl.trainer, wqe.study.worker.loop, wqe.study.pool"


_STARTS: list[float] = []


def worker_start_seconds() -> float:
    """The CPU seconds a fresh worker process takes to start (Python, torch, the trainer and the worker loop
    imported), measured by starting one, once per process: a spawned worker pays them before its first pack."""
    if not _STARTS:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-c", WORKER_IMPORTS], check=True, capture_output=True, timeout=600)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        _STARTS.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return _STARTS[0]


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

    def __init__(self, clock: Callable[[], float], seconds: float, min_steps: int, last: int) -> None:
        self.clock = clock
        self.times: list[float] = []
        self.seconds, self.min_steps, self.last = seconds, min_steps, last
        self.rss = rss_bytes()
        self.last_rss = 0.0
        self.stopped = False

    def __call__(self) -> bool:
        now = self.clock()
        self.times.append(now)
        if now - self.last_rss >= RSS_EVERY_S:
            self.rss, self.last_rss = max(self.rss, rss_bytes()), now
        n, spent = len(self.times), now - self.times[0]
        # (the last step the hook is asked after: stopping there checkpoints the pack, which sizes its states)
        self.stopped = (spent >= self.seconds and n > self.min_steps) or spent >= 3 * self.seconds or n >= self.last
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
        # keep_stopped: a pilot run that fails (diverges) is still timed in its pack, not dropped from it, so a
        # failure seen in a few seconds of pilot does not shrink the estimate of the whole study (an upper bound)
        train_runs(cfgs, members, device=device, callbacks=callbacks, checkpointing=plan, keep_stopped=True)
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
    runs, steps_total = len(cfgs), cfgs[0].steps
    obs = max(m.observation_steps for m in members[0])
    pilot_obs = min(obs, PILOT_OBSERVATION)
    timed = [c.model_copy(update={"test_interval": 10**9, "test_steps": None}) for c in cfgs]
    cut = [[m.model_copy(update={"observation_steps": min(m.observation_steps, pilot_obs)}) for m in ms]
           for ms in members]
    episodes = [_Episodes() for _ in cfgs]
    states: list[int] = []
    hook = _Stamps(clock, seconds=seconds, min_steps=pilot_obs + MIN_TRAIN_STEPS, last=steps_total - 1)
    t0 = clock()
    _call(timed, cut, device, Checkpointing(save=lambda i, st: states.append(_state_bytes(st)), every_s=float("inf"),
                                            stop=hook), episodes)
    ends = list(hook.times)
    if not hook.stopped:  # a one-step pack: the hook is never asked; the call's end is its step's end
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
    episode_steps = sum(lengths) / len(lengths) if lengths else float(limit or steps_total)
    filled = min(len(ends), max(m.memory_size for m in members[0]))
    base = hook.rss - replay_bytes(filled, *dims, runs=runs)
    # The startup is mostly the step-0 test episode of every run in lockstep, which is what a later test costs
    # too (building the pack is a small part of it: the test cost is a little over).
    return PackMeasure(runs=runs, startup_s=startup, obs_step_s=obs_step, train_step_s=train_step,
                       test_episode_s=startup / runs, episode_steps=episode_steps, base_bytes=max(0, base),
                       state_bytes=max(states) if states else None,
                       pilot_s=time.perf_counter() - started)
