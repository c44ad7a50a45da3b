"""Training one ensemble on one task: the loop of paper Section 3.2, readable top to bottom.

Choices where the paper is silent (docs/method.md lists them with what the authors' code did):
- ``steps`` counts training environment steps, and training stops after exactly that many (a last episode
  cut short is not recorded); greedy test episodes come on top and are not stored.
- Episodes end by termination (a terminal state: stored without bootstrap) or truncation (the time limit:
  stored with bootstrap). Every run of a pack has its own episodes: a run whose episode ends is reset at once
  (gymnasium's SAME_STEP autoreset) while its pack-mates go on, so every step is one transition per run.
- A test episode (greedy ensemble action, no noise, a separate env copy per run) runs before training (step
  0, the untrained policy) and then, per run, after every ``test_interval`` of that run's training episodes;
  or, with ``test_steps`` set, for every run after every ``test_steps`` training steps. Episode counts are
  the paper's schedule and suit fixed-length tasks; on tasks whose episodes vary from tens of steps to the
  time limit (Hopper falls early, stands late) a schedule in steps keeps the test points evenly spread over
  training and equal across runs, so the last-``metric_window`` metric always covers the same share of
  training. The performance is the mean return of the run's last ``metric_window`` tests after step 0 (the
  step-0 test counts only if it is the only one).
- A run whose task raises, or returns a NaN, stops there and is recorded with the task's error; the other
  runs of its pack go on. A stopped run (failed, or stopped by its callback: a tuner's pruner) leaves the
  pack's compute at the end of that step.
- The first ``observation_steps`` transitions (the largest over members) come from a uniformly random policy
  and nothing trains before them. Afterwards exploration is OU noise added to the acting action, then clipped
  to the action bounds before the env step and before storing. The OU parameters are the acting member's in
  alternate mode and the members' mean in online mode (every paper preset gives them all theta 0.15, sigma 1),
  sigma in action units (a member with ``noise_units = "half_range"``, TD3's and SAC's default, is scaled by the
  action half-range per dimension first).
- Alternate mode: member ``k = e mod n`` acts for the whole training episode number ``e`` of its run
  (0-based, test episodes excluded, so every member gets equal turns, unlike the authors' code).
- Online mode: the ensemble acts (Eq. 9), except that with probability ``member_epsilon`` per training step
  (after the random phase) a uniformly chosen member's actor acts instead, as in the authors' code (0.05 in
  the reproduction specs, 0 by default); the OU noise is added either way.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from wqe.envs import eval_options, resolve_env
from wqe.envs.vector import (CheckpointUnsupported, env_state, errors, final_observations, keep_copies,
                             load_env_state, load_vector_states, make_contained, make_vector, vector_states)
from wqe.measure import performance
from wqe.rl import state
from wqe.rl.config import MemberConfig, TrainConfig
from wqe.rl.ensemble import EnsemblePack, Layout
from wqe.rl.evaluation import GreedyTests
from wqe.rl.packing import PackKey as PackKey, pack_key as pack_key  # re-exported (queue, tests)
from wqe.rl.precision import pack_shape, pilot_seconds, resolve_precision
from wqe.rl.records import Callback, EpisodeRecord, RunResult, TestRecord, as_callback
from wqe.rl.replay import OUNoise, ReplayBuffer
from wqe.rl.state import STATE_FORMAT, STATE_KEYS, RunStreams, run_identity

__all__ = ["CHECKPOINT_SECONDS", "STATE_FORMAT", "STATE_KEYS", "Callback", "Checkpointing", "EpisodeRecord",
           "PackKey", "RunResult", "TestRecord", "denormals_flushed", "pack_key", "resolve_device", "run_identity",
           "train", "train_runs"]

#: Seconds between checkpoints by default (``WQE_CHECKPOINT_SECONDS`` and the workers' option set it).
CHECKPOINT_SECONDS = 600.0
log = logging.getLogger(__name__)


@dataclass
class Checkpointing:
    """Where a pack's runs save their state, how often, and the states they resume from.

    ``save(i, state)`` stores run i's state (``wqe.rl.checkpoint.RunCheckpoint.save`` in a study; the state's
    format: ``wqe.rl.state``); ``resume[i]`` is run i's saved state or None. A pack resumes all its runs or
    none, all from one step. ``stop``, asked after every step: True makes the pack checkpoint at once and
    raise KeyboardInterrupt (a Ctrl-C that loses no training). ``clock`` is the time source the interval is
    measured on (tests pass their own)."""

    save: Callable[[int, dict[str, Any]], Any] | None = None
    every_s: float = CHECKPOINT_SECONDS
    resume: Sequence[dict[str, Any] | None] | None = None
    stop: Callable[[], bool] | None = None
    clock: Callable[[], float] = time.monotonic


def resolve_device(device: str) -> torch.device:
    """``auto`` picks cuda when available; ``cuda`` without a GPU is a clear error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for, but torch sees no CUDA device")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise ValueError(f"unknown device {device!r}: choose auto, cpu or cuda")
    return torch.device(device)


def train(config: TrainConfig, members: list[MemberConfig], device: str = "auto",
          callback: Callback | None = None, layout: Layout = "group",
          checkpointing: Checkpointing | None = None) -> RunResult:
    """Train one ensemble as ``config`` says and return its curves and performance."""
    return train_runs([config], [members], device, [callback], layout, checkpointing)[0]


def train_runs(configs: Sequence[TrainConfig], members: Sequence[Sequence[MemberConfig]], device: str = "auto",
               callbacks: Sequence[Callback | None] | None = None, layout: Layout = "group",
               checkpointing: Checkpointing | None = None, keep_stopped: bool = False) -> list[RunResult]:
    """Train R runs in lockstep in this process (one pack); returns each run's result, in order.

    Every run keeps its own random streams, replay buffer, noise, W and aggregation, so its numbers do not
    depend on which runs share the pack beyond float rounding. The runs must agree on :func:`pack_key`.
    With ``checkpointing``, runs save their state every ``every_s`` seconds and a pack given saved states
    goes on from them: the result (curves, W trace, performance) is the uninterrupted run's, bit for bit.
    A callback that does not subclass :class:`Callback` but has its methods works as well.

    A run that fails or that its callback stops (a tuner's pruner) leaves the pack's compute at the end of
    that step; its pack-mates go on bit for bit as before. ``keep_stopped`` keeps such runs computed until
    the pack ends, as before they left (what ``benchmarks/pruning_saving.py`` compares against).
    """
    if not configs or len(configs) != len(members):
        raise ValueError("one member list per run config, and at least one run")
    keys = {pack_key(c, m) for c, m in zip(configs, members)}
    if len(keys) > 1:
        raise ValueError("runs packed together need the same env, steps, test schedule and precision, the same "
                         "observation steps and memory size, and the same member shapes (DDPG members: the same "
                         "number of members and smallest minibatch)")
    flushed = denormals_flushed()
    torch.set_flush_denormal(True)  # Adam moments of dead ReLUs go subnormal; flushing gave 1.35-1.7x here
    try:
        return _train(list(configs), [list(m) for m in members], device,
                      list(callbacks) if callbacks is not None else [None] * len(configs), layout,
                      checkpointing or Checkpointing(), keep_stopped)
    finally:
        torch.set_flush_denormal(flushed)  # the processor flag is global: leave the caller's setting as it was


def denormals_flushed() -> bool:
    """Whether this thread currently flushes subnormal floats to zero."""
    tiny = torch.tensor([1e-30], dtype=torch.float32)
    return bool((tiny * 1e-10).item() == 0.0)


def stream_seeds(seed: int) -> list[int]:
    """The nine random streams' seeds of a run with ``seed``, in their fixed order."""
    # Nine independent streams per run: init, replay, noise, random policy, train env, test env, the
    # online-mode member epsilon, the TD3/SAC learners' noise, and SAC's samples when it acts alone.
    # SeedSequence children depend only on their index, so streams added later left the earlier ones as
    # they were (a DDPG run never draws from the last two).
    return [int(s.generate_state(1, np.uint64)[0] >> 1) for s in np.random.SeedSequence(seed).spawn(9)]


def _train(configs: list[TrainConfig], members: list[list[MemberConfig]], device: str,
           callbacks: list[Callback | None], layout: Layout, checkpointing: Checkpointing,
           keep_stopped: bool) -> list[RunResult]:
    dev = resolve_device(device)
    cfg0, runs = configs[0], len(configs)
    info = resolve_env(cfg0.env, cfg0.env_modules)
    streams = tuple(zip(*(stream_seeds(c.seed) for c in configs)))

    env = make_vector(info.env_id, runs, cfg0.env_modules, cfg0.vector_env, **cfg0.env_options)
    try:
        # Test episodes: one copy per run, stepped only while that run tests (runs of a pack test at their
        # own times when episodes vary), without training-only options such as random starts.
        test_envs = [make_contained(info.env_id, cfg0.env_modules, **eval_options(cfg0.env_options))
                     for _ in range(runs)]
    except BaseException:
        env.close()
        raise
    try:
        return _loop(PackRun(configs, members, dev, callbacks, layout, env, test_envs, streams, checkpointing,
                             keep_stopped))
    finally:
        env.close()  # the env made here holds every copy, those of runs that left the pack included
        for e in test_envs:
            e.close()


def _loop(run: PackRun) -> list[RunResult]:
    """The training loop of Section 3.2 for one pack: every iteration is one environment step of every run."""
    run.start()
    run.drop_stopped()
    while run.step < run.steps and run.alive.any():
        # ---- algorithm: act, step, store, learn (Sec. 3.2) ----
        actions = run.act()
        ended = run.store(actions)
        run.learn()
        # ---- plumbing: records, tests, checkpoints ----
        due = run.end_episodes(ended)
        if due:
            run.test(due)
        run.drop_stopped()  # runs that failed or were pruned this step leave the pack's compute
        run.checkpoint_if_due()
    return run.finish()


class PackRun:
    """One pack's training in progress: its ensembles, replay buffer, every run's random streams and place in
    training, and the steps of :func:`_loop`.

    ``act``, ``store`` and ``learn`` are the algorithm; ``end_episodes``, ``test``, ``checkpoint_if_due`` and
    ``finish`` the plumbing. A run whose task failed (``fail``) or whose callback stopped it stops training
    (``alive``) and leaves the pack at the end of that step (``drop_stopped``); its pack-mates go on.

    Rows and runs: everything per run that the steps compute with (configs, streams, the ensemble's programs,
    the replay buffer, env copies, ``episodes``, ``obs``...) has one row per run still in the pack, and
    ``live[row]`` is that run's index in the pack as it started: ``results``, the time accounts and the
    checkpoints' ``save(i, ...)`` are by that index. ``runs`` is the number of rows."""

    def __init__(self, configs: list[TrainConfig], members: list[list[MemberConfig]], dev: torch.device,
                 callbacks: list[Any], layout: Layout, env: Any, test_envs: list[Any], seeds: tuple,
                 ckpt: Checkpointing, keep_stopped: bool = False) -> None:
        cfg0, runs = configs[0], len(configs)
        s_init, s_replay, s_noise, s_policy, s_env, s_eval, s_eps, s_learn, s_sample = seeds
        self.configs, self.members, self.runs, self.cfg, self.steps = configs, members, runs, cfg0, cfg0.steps
        self.env, self.env_seeds, self.ckpt, self.keep_stopped = env, list(s_env), ckpt, keep_stopped
        obs_dim = int(np.prod(env.single_observation_space.shape))
        act_dim = int(np.prod(env.single_action_space.shape))
        self.low = env.single_action_space.low.astype(np.float64)
        self.high = env.single_action_space.high.astype(np.float64)
        # "auto" resolves here, once per pack, on this machine; a resumed pack keeps its saved precision.
        saved = state.resumed_precision(ckpt.resume, cfg0) if cfg0.precision == "auto" else None
        self.precision = saved or resolve_precision(
            cfg0.precision, dev, pack_shape(members, obs_dim, act_dim, layout, dev),
            lambda: pilot_seconds(members, obs_dim, act_dim, self.low, self.high, dev, layout))
        if cfg0.precision == "auto":
            log.info("precision auto: %s for this pack of %d runs on %s", self.precision, runs, dev)
        self.pack = EnsemblePack(members, obs_dim, act_dim, self.high, [c.aggregation for c in configs],
                                 [c.weight_lr for c in configs], [c.td_units for c in configs], s_init, dev, layout,
                                 action_low=self.low, noise_seeds=list(zip(s_learn, s_sample)),
                                 precision=self.precision)
        self.n = self.pack.n
        self.buffer = ReplayBuffer(max(m.memory_size for m in members[0]), obs_dim, act_dim, device=dev, runs=runs)
        self.replay_gens = [torch.Generator().manual_seed(s) for s in s_replay]
        self.half = (self.high - self.low) / 2  # the action half-range per dimension: what scales relative noise
        # Each member's exploration sigma in action units, computed once (alternate mode samples it every step).
        self.sigmas = [[m.exploration_sigma(self.half) for m in ms] for ms in members]
        noises = [OUNoise(act_dim, float(np.mean([m.ou_theta for m in ms])), self._mean_sigma(ms),
                          np.random.default_rng(s)) for ms, s in zip(members, s_noise)]
        self.streams = [RunStreams(g, np.random.default_rng(p), nz, np.random.default_rng(e))
                        for g, p, nz, e in zip(self.replay_gens, s_policy, noises, s_eps)]
        self.observation_steps = max(m.observation_steps for m in members[0])
        self.online = np.array([c.mode == "online" for c in configs])
        self.epsilon = np.array([c.member_epsilon if c.mode == "online" else 0.0 for c in configs])
        self.results = [RunResult(config=c.model_dump(), members=[m.model_dump() for m in ms],
                                  precision=self.precision) for c, ms in zip(configs, members)]
        self.callbacks = [as_callback(cb) for cb in callbacks]
        self.identities = [run_identity(c, ms) for c, ms in zip(configs, members)]
        self.greedy = GreedyTests(self.pack, test_envs, s_eval, obs_dim, self.low, self.high)
        self.alive = np.ones(runs, dtype=bool)  # a run whose task failed stops here; its pack-mates go on
        self.live = list(range(runs))  # row -> the run's index in the pack as it started
        self.windows = [c.metric_window for c in configs]  # by run index, for finish
        self.started = time.perf_counter()
        self.step = 0
        self.episodes = np.zeros(runs, dtype=np.int64)  # finished training episodes, per row
        self.ret = np.zeros(runs)  # the return so far of each row's episode
        self.obs = np.zeros((runs, obs_dim), dtype=np.float32)
        # Time accounts by run index: seconds before the checkpoint resumed from (and the run's share); its share
        # of this pack's time (each stretch split among the runs then in it, up to ``charged``); when it left.
        self.prior_wall, self.prior_compute = np.zeros(runs), np.zeros(runs)
        self.compute, self.charged, self.left_at = np.zeros(runs), self.started, np.full(runs, np.nan)
        self.last_checkpoint = 0.0

    @property
    def test_envs(self) -> list[Any]:
        """Each row's test env copy."""
        return self.greedy.envs

    # ------------------------------------------------------------------------------------------- algorithm
    def act(self) -> np.ndarray:
        """Every run's action ``[R, act]``: uniformly random in the observation phase, then its acting policy
        with OU noise on top, clipped to the action box."""
        actor = self.episodes % self.n  # alternate mode: member e mod n acts for the run's whole episode e
        if len(self.buffer) < self.observation_steps:
            return np.stack([s.policy.uniform(self.low, self.high) for s in self.streams])
        a = self._policy_actions(actor)
        return np.clip(a + self._exploration(actor), self.low, self.high)

    def _policy_actions(self, actor: np.ndarray) -> np.ndarray:
        # Online mode: the ensemble's action (Eq. 9); alternate mode: member ``actor[r]``'s own action.
        online, pack, obs = self.online, self.pack, self.obs
        if online.all():
            return pack.act(obs, self._explore_members())[0]
        if not online.any():
            return pack.member_actions(obs, actor, explore=True)
        return np.where(online[:, None], pack.act(obs, self._explore_members())[0],
                        pack.member_actions(obs, actor, explore=True))

    def _explore_members(self) -> np.ndarray | None:
        # The authors' online mode: with probability epsilon a uniformly chosen member acts this step
        # (wce_ddpg.py's rnd_epsilon_action). Each run draws from its own stream, and only if it explores.
        if not self.epsilon.any():
            return None
        k = np.full(self.runs, -1, dtype=np.int64)
        for i in np.flatnonzero(self.epsilon > 0):
            if self.streams[i].epsilon.random() < self.epsilon[i]:
                k[i] = self.streams[i].epsilon.integers(self.n)
        return k

    def _mean_sigma(self, ms: Sequence[MemberConfig]) -> float | np.ndarray:
        # Online mode's OU sigma: the members' mean, in action units. With every member in action units it is
        # the scalar mean it always was (bit for bit); otherwise per action dimension.
        if all(m.noise_units == "action" for m in ms):
            return float(np.mean([m.ou_sigma for m in ms]))
        return np.mean([np.broadcast_to(m.exploration_sigma(self.half), self.half.shape) for m in ms], axis=0)

    def _exploration(self, actor: np.ndarray) -> np.ndarray:
        # OU noise with the members' mean parameters (online) or the acting member's (alternate), in action units.
        noise = np.stack([s.noise.sample() if on else s.noise.sample(ms[k].ou_theta, sig[k])
                          for s, on, ms, sig, k in zip(self.streams, self.online, self.members, self.sigmas, actor)])
        # A SAC member acting alone explores by sampling its policy: no noise on top (docs/method.md).
        sampled = np.array([not on and ms[k].algo == "sac" for on, ms, k in zip(self.online, self.members, actor)])
        return np.where(sampled[:, None], 0.0, noise)

    def store(self, actions: np.ndarray) -> np.ndarray:
        """Step every run's env and store its transition; returns which runs' episodes ended ``[R]``."""
        next_obs, r, terminated, truncated, step_info = self.env.step(actions.astype(np.float32))
        # A terminated transition is stored without bootstrap, a truncated one with it (replay.py).
        self.buffer.add(self.obs, actions, r, final_observations(next_obs, step_info), terminated)
        self.obs = next_obs  # the autoreset already started the next episode where one ended
        self.ret += r
        self.step += 1
        for i, error in enumerate(errors(step_info, self.runs)):
            if error:
                self.fail(i, error)
        return terminated | truncated

    def learn(self) -> None:
        """The members' and W's updates due after this step (Eqs. 3-6 and 10), once the observation phase is over."""
        if len(self.buffer) >= self.observation_steps:
            self.pack.train_step(self.buffer, self.replay_gens)

    # -------------------------------------------------------------------------------------------- plumbing
    def fail(self, i: int, error: str) -> None:
        """Stop run i here with its task's error (its first one counts)."""
        if self.alive[i]:
            self.alive[i] = False
            self.results[self.live[i]].error, self.results[self.live[i]].steps = error, self.step

    def drop_stopped(self) -> None:
        """Take the runs that stopped (failed, or stopped by their callback) out of every part of the pack's
        compute: the ensemble's programs and W, the replay buffer, the env copies, test envs, streams and the
        loop's per-row arrays. Their results stay as they stopped; the others go on bit for bit as before (a
        run's numbers never depend on its pack-mates). Nothing is dropped once every run has stopped (the
        loop ends) or after the last step (nothing is left to save), nor with ``keep_stopped``."""
        if self.keep_stopped or self.step >= self.steps or self.alive.all() or not self.alive.any():
            return
        rows = [int(r) for r in np.flatnonzero(self.alive)]
        self._charge()  # the stretch so far is shared with the runs that leave now
        self.left_at[[self.live[r] for r in range(self.runs) if not self.alive[r]]] = self.charged - self.started
        for part in (self.pack, self.buffer, self.greedy):  # each keeps its own state's rows
            part.keep(rows)
        self.env = keep_copies(self.env, rows)
        (self.live, self.configs, self.members, self.callbacks, self.identities, self.streams, self.sigmas,
         self.replay_gens, self.env_seeds) = ([xs[r] for r in rows] for xs in (
            self.live, self.configs, self.members, self.callbacks, self.identities, self.streams, self.sigmas,
            self.replay_gens, self.env_seeds))
        self.online, self.epsilon, self.episodes = self.online[rows], self.epsilon[rows], self.episodes[rows]
        self.ret, self.obs = self.ret[rows], self.obs[rows]
        self.runs, self.alive = len(rows), np.ones(len(rows), dtype=bool)

    def _charge(self) -> None:
        # Split the pack's seconds since the last charge equally among the runs in it now.
        now = time.perf_counter()
        self.compute[self.live] += (now - self.charged) / self.runs
        self.charged = now

    def end_episodes(self, ended: np.ndarray) -> list[int]:
        """Record the training episodes that ended and restart their noise; returns the runs due a test."""
        due = []
        for i in np.flatnonzero(ended & self.alive):
            self.episodes[i] += 1
            rec = EpisodeRecord(int(self.episodes[i]), self.step, float(self.ret[i]))
            self.results[self.live[i]].episodes.append(rec)
            self.callbacks[i].on_episode(rec)
            self.ret[i] = 0.0
            self.streams[i].noise.reset()
            if self.cfg.test_steps is None and self.episodes[i] % self.cfg.test_interval == 0:
                due.append(int(i))
        if self.cfg.test_steps is not None and self.step % self.cfg.test_steps == 0:
            due = [i for i in range(self.runs) if self.alive[i]]
        return due

    def test(self, rows: list[int], first: bool = False) -> None:
        """A greedy test episode of each run in ``rows`` (``wqe.rl.evaluation``), recorded and reported; a
        callback's ``stop_run`` stops its run there (not at the end)."""
        points, failed = self.greedy.run(self.step, self.episodes, rows, first)
        for i, error in failed.items():
            self.fail(i, error)
        for i, point in points:
            res, cb = self.results[self.live[i]], self.callbacks[i]
            res.tests.append(point)
            cb.on_test(point)
            if cb.stop_run and self.alive[i] and self.step < self.steps:
                self.alive[i] = False
                res.pruned_at = res.steps = self.step

    def start(self) -> None:
        """Resume every run from its checkpoint, or test the untrained policies (step 0) and reset the envs."""
        ckpt = self.ckpt
        resume = list(ckpt.resume) if ckpt.resume is not None else [None] * self.runs
        if len(resume) != self.runs:
            raise ValueError("one resume state (or None) per run")
        if any(st is not None for st in resume):
            if any(st is None for st in resume):
                raise ValueError("a pack resumes all its runs from checkpoints, or none")
            self.resume(resume)
            if isinstance(ckpt.resume, list):
                ckpt.resume.clear()  # the loaded states are in the pack now; a replay buffer can be 168 MB
            ckpt.resume = resume = None
        else:
            self.test(list(range(self.runs)), first=True)
            self.obs, _ = self.env.reset(seed=self.env_seeds)
        self.last_checkpoint = ckpt.clock()

    def resume(self, states: list[dict[str, Any]]) -> None:
        """Load every run's saved state (``wqe.rl.state``): training goes on from the step they were taken at.
        Only at the start, when row i is run i."""
        step = state.check(states, self.identities)
        self.pack.load_run_states(dict(enumerate(st["ensemble"] for st in states)))
        for i, st in enumerate(states):
            (self.episodes[i], self.ret[i], self.obs[i], self.prior_wall[i],
             self.prior_compute[i]) = state.restore(st, i, self.buffer, self.streams[i], self.results[i])
            load_env_state(self.test_envs[i], st["test_env"])
        load_vector_states(self.env, [st["env"] for st in states])
        self.step = step

    def checkpoint_if_due(self) -> None:
        """Checkpoint every ``every_s`` seconds; on a stop request checkpoint now and raise KeyboardInterrupt."""
        ckpt, saved = self.ckpt, False
        if ckpt.save is not None and self.step < self.steps and ckpt.clock() - self.last_checkpoint >= ckpt.every_s:
            self.checkpoint()
            self.last_checkpoint, saved = ckpt.clock(), True
        if ckpt.stop is not None and self.step < self.steps and ckpt.stop():
            if ckpt.save is not None and not saved:
                self.checkpoint()
            raise KeyboardInterrupt

    def checkpoint(self) -> None:
        """Save every live run's state (``wqe.rl.state``) whose callback agrees; unsupported envs turn it off."""
        # Everything reported so far is made durable first (on_checkpoint), then each run's state is
        # written: a kill between the two leaves points past the old checkpoint, which a resume replaces.
        try:
            blobs = vector_states(self.env)
        except CheckpointUnsupported as err:
            log.warning("checkpoints are off for this pack: %s", err)
            self.ckpt.save = None
            return
        self._charge()
        for i in np.flatnonzero(self.alive):
            if not self.callbacks[i].on_checkpoint():
                continue
            try:
                self.ckpt.save(self.live[i], self._capture(int(i), blobs[i]))
            except CheckpointUnsupported as err:
                log.warning("checkpoints are off for this pack: %s", err)
                self.ckpt.save = None
                return
            except OSError as err:  # a full disk costs the run its protection, not its training
                log.warning("run %d of the pack: checkpoint at step %d not written: %s", self.live[i], self.step, err)

    def _capture(self, i: int, env_blob: bytes) -> dict[str, Any]:
        # Row i's whole state at a step boundary: resuming from it is the next loop iteration of this run
        # (the caller charged the time so far).
        run = self.live[i]
        return state.capture(
            identity=self.identities[i], step=self.step, episodes=int(self.episodes[i]), ret=float(self.ret[i]),
            obs=self.obs[i], wall_seconds=self.prior_wall[run] + time.perf_counter() - self.started,
            compute_seconds=self.prior_compute[run] + self.compute[run],
            result=self.results[run], ensemble=self.pack.run_state(i), replay=self.buffer.run_state(i),
            streams=self.streams[i], env=env_blob, test_env=env_state(self.test_envs[i]))

    def finish(self) -> list[RunResult]:
        """Every run's result: its steps, performance (the mean of its last tests) and time (a run that left
        the pack early: its time until then)."""
        self._charge()
        wall = self.charged - self.started
        for i, (res, window) in enumerate(zip(self.results, self.windows)):
            res.steps = self.step if res.error is None and res.pruned_at is None else res.steps
            res.performance = performance(res.tests, window) if res.error is None else float("nan")
            res.wall_seconds = self.prior_wall[i] + (wall if np.isnan(self.left_at[i]) else self.left_at[i])
            res.compute_seconds = self.prior_compute[i] + self.compute[i]
        return self.results
