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
  runs of its pack go on.
- The first ``observation_steps`` transitions (the largest over members) come from a uniformly random policy
  and nothing trains before them. Afterwards exploration is OU noise added to the acting action, then clipped
  to the action bounds before the env step and before storing. The OU parameters are the acting member's in
  alternate mode and the members' mean in online mode (every preset gives them all theta 0.15, sigma 1).
- Alternate mode: member ``k = e mod n`` acts for the whole training episode number ``e`` of its run
  (0-based, test episodes excluded, so every member gets equal turns, unlike the authors' code).
- Online mode: the ensemble acts (Eq. 9), except that with probability ``member_epsilon`` per training step
  (after the random phase) a uniformly chosen member's actor acts instead, as in the authors' code (0.05 in
  the reproduction specs, 0 by default); the OU noise is added either way.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Protocol, Sequence

import numpy as np
import torch

from wqe.envs import eval_options, resolve_env
from wqe.envs.vector import (CheckpointUnsupported, env_state, errors, final_observations, load_env_state,
                             load_vector_states, make_contained, make_vector, vector_states)
from wqe.measure import performance
from wqe.rl.config import PER_RUN_FIELDS, MemberConfig, TrainConfig
from wqe.rl.ensemble import EnsemblePack, Layout, shape_key
from wqe.rl.replay import OUNoise, ReplayBuffer

#: Seconds between checkpoints by default (``WQE_CHECKPOINT_SECONDS`` and the workers' option set it).
CHECKPOINT_SECONDS = 600.0
#: The layout of a checkpoint's run state; a file of another format restarts its run clean.
STATE_FORMAT = 1
#: What a run state holds at its top level (a file without one of them restarts its run clean).
STATE_KEYS = frozenset({"format", "identity", "step", "episodes", "ret", "obs", "wall_seconds", "curves", "ensemble",
                        "replay", "streams", "env", "test_env"})
log = logging.getLogger(__name__)


@dataclass
class TestRecord:
    """One greedy test episode: its return, W, how often each actor was chosen, mean |TD| per critic."""

    __test__ = False  # not a pytest class

    step: int
    episode: int
    ret: float
    weights: list[float]
    choices: list[int]
    mean_abs_td: list[float]


@dataclass
class EpisodeRecord:
    """One training episode's return, with the training step count at its end and who acted."""

    episode: int
    step: int
    ret: float


@dataclass
class RunResult:
    """Everything a run produced: curves, W trace, action counts, the final performance."""

    config: dict[str, Any]
    members: list[dict[str, Any]]
    episodes: list[EpisodeRecord] = field(default_factory=list)
    tests: list[TestRecord] = field(default_factory=list)
    performance: float = float("nan")
    wall_seconds: float = 0.0
    #: The run's share of its packs' process time: each pack's wall time divided by its runs, summed over the
    #: packs it trained in (a resumed run's earlier packs included).
    compute_seconds: float = 0.0
    steps: int = 0
    error: str | None = None  # why the run stopped early (its task raised), None if it trained to the end
    pruned_at: int | None = None  # the step its callback stopped it at (a tuner's pruner), None if it did not

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (non-finite numbers become None)."""
        return _json_safe(asdict(self))


def _json_safe(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


class Callback(Protocol):
    """Receives progress as the run goes (the CLI's progress bar, a study's store writer).

    A callback may also have ``on_checkpoint() -> bool``: called just before the run's checkpoint is written,
    it makes everything reported so far durable (a study writes it to the store) and answers whether the
    checkpoint may be written (False: this run is no longer ours to save). A callback whose attribute
    ``stop_run`` is true after ``on_test`` stops its run there (a tuner's pruner); its pack-mates go on."""

    def on_episode(self, rec: EpisodeRecord) -> None: ...

    def on_test(self, point: TestRecord) -> None: ...


@dataclass
class Checkpointing:
    """Where a pack's runs save their state, how often, and the states they resume from.

    ``save(i, state)`` stores run i's state (``wqe.rl.checkpoint.RunCheckpoint.save`` in a study);
    ``resume[i]`` is run i's saved state or None. A pack resumes all its runs or none, all from one step.
    ``stop``, asked after every step: True makes the pack checkpoint at once and raise KeyboardInterrupt (a
    Ctrl-C that loses no training). ``clock`` is the time source the interval is measured on (tests pass
    their own)."""

    save: Callable[[int, dict[str, Any]], Any] | None = None
    every_s: float = CHECKPOINT_SECONDS
    resume: Sequence[dict[str, Any] | None] | None = None
    stop: Callable[[], bool] | None = None
    clock: Callable[[], float] = time.monotonic


def run_identity(config: TrainConfig, members: Sequence[MemberConfig]) -> str:
    """A digest of everything that defines a run (its config with the seed, every member): a checkpoint
    resumes only the run it was written by."""
    text = json.dumps([config.model_dump(mode="json"), [m.model_dump(mode="json") for m in members]],
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def resolve_device(device: str) -> torch.device:
    """``auto`` picks cuda when available; ``cuda`` without a GPU is a clear error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for, but torch sees no CUDA device")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise ValueError(f"unknown device {device!r}: choose auto, cpu or cuda")
    return torch.device(device)


def pack_key(config: TrainConfig, members: Sequence[MemberConfig]) -> tuple:
    """What runs must share to train in one lockstep pack: the run config outside
    :data:`~wqe.rl.config.PER_RUN_FIELDS` (task, length, test schedule, precision), the observation phase and
    the replay capacity; and either the member shapes position by position (runs of one ensemble), or, for
    DDPG members, only the number of members and the smallest minibatch: DDPG runs of different ensembles
    pack together (``EnsemblePack`` stacks each shape across them).

    Seeds, aggregation, mode, W settings and every member hyperparameter that is not a shape may differ.
    """
    shared = {k: v for k, v in config.model_dump().items() if k not in PER_RUN_FIELDS}
    shared["env"] = resolve_env(config.env, config.env_modules).env_id  # an alias and its id are one task
    base = (repr(sorted(shared.items())), max(m.observation_steps for m in members),
            max(m.memory_size for m in members))
    if all(m.algo == "ddpg" for m in members):
        return (*base, "ddpg", len(members), min(m.minibatch for m in members))
    return (*base, tuple(shape_key(m) for m in members))


def train(config: TrainConfig, members: list[MemberConfig], device: str = "auto",
          callback: Callback | None = None, layout: Layout = "group",
          checkpointing: Checkpointing | None = None) -> RunResult:
    """Train one ensemble as ``config`` says and return its curves and performance."""
    return train_runs([config], [members], device, [callback], layout, checkpointing)[0]


def train_runs(configs: Sequence[TrainConfig], members: Sequence[Sequence[MemberConfig]], device: str = "auto",
               callbacks: Sequence[Callback | None] | None = None, layout: Layout = "group",
               checkpointing: Checkpointing | None = None) -> list[RunResult]:
    """Train R runs in lockstep in this process (one pack); returns each run's result, in order.

    Every run keeps its own random streams, replay buffer, noise, W and aggregation, so its numbers do not
    depend on which runs share the pack beyond float rounding. The runs must agree on :func:`pack_key`.
    With ``checkpointing``, runs save their state every ``every_s`` seconds and a pack given saved states
    goes on from them: the result (curves, W trace, performance) is the uninterrupted run's, bit for bit.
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
                      checkpointing or Checkpointing())
    finally:
        torch.set_flush_denormal(flushed)  # the processor flag is global: leave the caller's setting as it was


def denormals_flushed() -> bool:
    """Whether this thread currently flushes subnormal floats to zero."""
    tiny = torch.tensor([1e-30], dtype=torch.float32)
    return bool((tiny * 1e-10).item() == 0.0)


def _stream_seeds(seed: int) -> list[int]:
    # Nine independent streams per run: init, replay, noise, random policy, train env, test env, the
    # online-mode member epsilon, the TD3/SAC learners' noise, and SAC's samples when it acts alone.
    # SeedSequence children depend only on their index, so streams added later left the earlier ones as
    # they were (a DDPG run never draws from the last two).
    return [int(s.generate_state(1, np.uint64)[0] >> 1) for s in np.random.SeedSequence(seed).spawn(9)]


def _train(configs: list[TrainConfig], members: list[list[MemberConfig]], device: str,
           callbacks: list[Callback | None], layout: Layout, checkpointing: Checkpointing) -> list[RunResult]:
    dev = resolve_device(device)
    cfg0, runs = configs[0], len(configs)
    info = resolve_env(cfg0.env, cfg0.env_modules)
    streams = tuple(zip(*(_stream_seeds(c.seed) for c in configs)))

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
        return _loop(configs, members, dev, callbacks, layout, env, test_envs, streams, checkpointing)
    finally:
        env.close()
        for e in test_envs:
            e.close()


def _loop(configs: list[TrainConfig], members: list[list[MemberConfig]], dev: torch.device,
          callbacks: list[Callback | None], layout: Layout, env: Any, test_envs: list[Any],
          seeds: tuple, ckpt: Checkpointing) -> list[RunResult]:
    cfg0, runs = configs[0], len(configs)
    s_init, s_replay, s_noise, s_policy, s_env, s_eval, s_eps, s_learn, s_sample = seeds
    obs_dim = int(np.prod(env.single_observation_space.shape))
    act_dim = int(np.prod(env.single_action_space.shape))
    low = env.single_action_space.low.astype(np.float64)
    high = env.single_action_space.high.astype(np.float64)

    pack = EnsemblePack(members, obs_dim, act_dim, high, [c.aggregation for c in configs],
                        [c.weight_lr for c in configs], [c.td_units for c in configs], s_init, dev, layout,
                        action_low=low, noise_seeds=list(zip(s_learn, s_sample)), precision=cfg0.precision)
    n = pack.n
    buffer = ReplayBuffer(max(m.memory_size for m in members[0]), obs_dim, act_dim, device=dev, runs=runs)
    replay_gens = [torch.Generator().manual_seed(s) for s in s_replay]
    policy_rngs = [np.random.default_rng(s) for s in s_policy]
    noises = [OUNoise(act_dim, float(np.mean([m.ou_theta for m in ms])), float(np.mean([m.ou_sigma for m in ms])),
                      np.random.default_rng(s)) for ms, s in zip(members, s_noise)]
    observation_steps = max(m.observation_steps for m in members[0])
    online = np.array([c.mode == "online" for c in configs])
    epsilon = np.array([c.member_epsilon if c.mode == "online" else 0.0 for c in configs])
    eps_rngs = [np.random.default_rng(s) for s in s_eps]

    def explore_members() -> np.ndarray | None:
        # The authors' online mode: with probability epsilon a uniformly chosen member acts this step
        # (wce_ddpg.py's rnd_epsilon_action). Each run draws from its own stream, and only if it explores.
        if not epsilon.any():
            return None
        k = np.full(runs, -1, dtype=np.int64)
        for i in np.flatnonzero(epsilon > 0):
            if eps_rngs[i].random() < epsilon[i]:
                k[i] = eps_rngs[i].integers(n)
        return k

    results = [RunResult(config=c.model_dump(), members=[m.model_dump() for m in ms]) for c, ms in zip(configs, members)]
    alive = np.ones(runs, dtype=bool)  # a run whose task failed stops here; its pack-mates go on
    started = time.perf_counter()

    def fail(i: int, error: str) -> None:
        if alive[i]:
            alive[i] = False
            results[i].error, results[i].steps = error, step

    def test(step: int, episodes: np.ndarray, rows: list[int], first: bool = False) -> None:
        # Greedy test episodes of the runs in ``rows``: the ensemble's action (Eq. 9), no noise, not stored.
        obs = np.zeros((runs, obs_dim), dtype=np.float32)
        for i in rows:
            obs[i], reset_info = test_envs[i].reset(seed=s_eval[i] if first else None)
            if "wqe_error" in reset_info:
                fail(i, reset_info["wqe_error"])
        active = [i for i in rows if alive[i]]
        ret, choices = np.zeros(runs), np.zeros((runs, n), dtype=np.int64)
        while active:
            a, k = pack.act(obs)
            a = np.clip(a, low, high).astype(np.float32)
            for i in list(active):
                choices[i, k[i]] += 1
                obs[i], r, terminated, truncated, step_info = test_envs[i].step(a[i])
                ret[i] += r
                if "wqe_error" in step_info:
                    fail(i, step_info["wqe_error"])
                if terminated or truncated:
                    active.remove(i)
        rows = [i for i in rows if alive[i]]
        weights, tds = pack.weights(), pack.pop_mean_abs_td(rows)
        for i, td in zip(rows, tds):
            point = TestRecord(step, int(episodes[i]), float(ret[i]), weights[i].tolist(), choices[i].tolist(), td)
            results[i].tests.append(point)
            if callbacks[i]:
                callbacks[i].on_test(point)
                if getattr(callbacks[i], "stop_run", False) and alive[i] and step < cfg0.steps:  # not at the end
                    alive[i] = False
                    results[i].pruned_at = results[i].steps = step

    identities = [run_identity(c, ms) for c, ms in zip(configs, members)]

    def capture(i: int, env_blob: bytes) -> dict[str, Any]:
        # Run i's whole state at a step boundary: resuming from it is the next loop iteration of this run.
        return {"format": STATE_FORMAT, "identity": identities[i], "step": step, "episodes": int(episodes[i]),
                "ret": float(ret[i]), "obs": np.array(obs[i], copy=True),
                "wall_seconds": prior_wall[i] + time.perf_counter() - started,
                "compute_seconds": prior_compute[i] + (time.perf_counter() - started) / runs,
                "curves": {"episodes": [asdict(e) for e in results[i].episodes],
                           "tests": [asdict(t) for t in results[i].tests]},
                "ensemble": pack.run_state(i), "replay": buffer.run_state(i),
                "streams": {"replay": replay_gens[i].get_state(), "policy": policy_rngs[i].bit_generator.state,
                            "noise": noises[i].state(), "epsilon": eps_rngs[i].bit_generator.state},
                "env": env_blob, "test_env": env_state(test_envs[i])}

    def restore(states: list[dict[str, Any]]) -> int:
        for i, st in enumerate(states):
            if st.get("format") != STATE_FORMAT or st.get("identity") != identities[i]:
                raise ValueError(f"run {i}: the checkpoint is of another format or another run configuration")
        if len({st["step"] for st in states}) > 1:
            raise ValueError("runs resumed into one pack must come from the same step")
        pack.load_run_states(dict(enumerate(st["ensemble"] for st in states)))
        for i, st in enumerate(states):
            buffer.load_run_state(i, st["replay"])
            replay_gens[i].set_state(st["streams"]["replay"])
            policy_rngs[i].bit_generator.state = st["streams"]["policy"]
            noises[i].load_state(st["streams"]["noise"])
            eps_rngs[i].bit_generator.state = st["streams"]["epsilon"]
            load_env_state(test_envs[i], st["test_env"])
            episodes[i], ret[i], obs[i], prior_wall[i] = st["episodes"], st["ret"], st["obs"], st["wall_seconds"]
            prior_compute[i] = st.get("compute_seconds", st["wall_seconds"])  # files written before it was kept
            results[i].episodes = [EpisodeRecord(**e) for e in st["curves"]["episodes"]]
            results[i].tests = [TestRecord(**t) for t in st["curves"]["tests"]]
        load_vector_states(env, [st["env"] for st in states])
        return int(states[0]["step"])

    def checkpoint() -> None:
        # Everything reported so far is made durable first (on_checkpoint), then each run's state is
        # written: a kill between the two leaves points past the old checkpoint, which a resume replaces.
        try:
            blobs = vector_states(env)
        except CheckpointUnsupported as err:
            log.warning("checkpoints are off for this pack: %s", err)
            ckpt.save = None
            return
        for i in np.flatnonzero(alive):
            hook = getattr(callbacks[i], "on_checkpoint", None)
            if hook is not None and not hook():
                continue
            try:
                ckpt.save(int(i), capture(int(i), blobs[i]))
            except CheckpointUnsupported as err:
                log.warning("checkpoints are off for this pack: %s", err)
                ckpt.save = None
                return
            except OSError as err:  # a full disk costs the run its protection, not its training
                log.warning("run %d of the pack: checkpoint at step %d not written: %s", i, step, err)

    episodes = np.zeros(runs, dtype=np.int64)  # finished training episodes, per run
    ret = np.zeros(runs)
    prior_wall = np.zeros(runs)  # training seconds before the checkpoint this call resumed from
    prior_compute = np.zeros(runs)  # and the run's share of them
    resume = list(ckpt.resume) if ckpt.resume is not None else [None] * runs
    if len(resume) != runs:
        raise ValueError("one resume state (or None) per run")
    if any(st is not None for st in resume):
        if any(st is None for st in resume):
            raise ValueError("a pack resumes all its runs from checkpoints, or none")
        obs = np.zeros((runs, obs_dim), dtype=np.float32)
        step = restore(resume)
        if isinstance(ckpt.resume, list):
            ckpt.resume.clear()  # the loaded states are in the pack now; a replay buffer can be 168 MB
        ckpt.resume = resume = None
    else:
        step = 0
        test(0, episodes, list(range(runs)), first=True)
        obs, _ = env.reset(seed=list(s_env))
    last_checkpoint = ckpt.clock()
    while step < cfg0.steps and alive.any():
        actor = episodes % n  # alternate mode: member e mod n acts for the run's whole episode e
        if len(buffer) < observation_steps:
            a = np.stack([rng.uniform(low, high) for rng in policy_rngs])
        else:
            if online.all():
                a = pack.act(obs, explore_members())[0]
            elif not online.any():
                a = pack.member_actions(obs, actor, explore=True)
            else:
                a = np.where(online[:, None], pack.act(obs, explore_members())[0],
                             pack.member_actions(obs, actor, explore=True))
            noise = np.stack([nz.sample() if on else nz.sample(ms[k].ou_theta, ms[k].ou_sigma)
                              for nz, on, ms, k in zip(noises, online, members, actor)])
            # A SAC member acting alone explores by sampling its policy: no noise on top (docs/method.md).
            sampled = np.array([not on and ms[k].algo == "sac" for on, ms, k in zip(online, members, actor)])
            a = np.clip(a + np.where(sampled[:, None], 0.0, noise), low, high)
        next_obs, r, terminated, truncated, step_info = env.step(a.astype(np.float32))
        # A terminated transition is stored without bootstrap, a truncated one with it (replay.py).
        buffer.add(obs, a, r, final_observations(next_obs, step_info), terminated)
        obs = next_obs  # the autoreset already started the next episode where one ended
        ret += r
        step += 1
        for i, error in enumerate(errors(step_info, runs)):
            if error:
                fail(i, error)
        if len(buffer) >= observation_steps:
            pack.train_step(buffer, replay_gens)
        due = []
        for i in np.flatnonzero((terminated | truncated) & alive):
            episodes[i] += 1
            rec = EpisodeRecord(int(episodes[i]), step, float(ret[i]))
            results[i].episodes.append(rec)
            if callbacks[i]:
                callbacks[i].on_episode(rec)
            ret[i] = 0.0
            noises[i].reset()
            if cfg0.test_steps is None and episodes[i] % cfg0.test_interval == 0:
                due.append(int(i))
        if cfg0.test_steps is not None and step % cfg0.test_steps == 0:
            due = [i for i in range(runs) if alive[i]]
        if due:
            test(step, episodes, due)
        saved = False
        if ckpt.save is not None and step < cfg0.steps and ckpt.clock() - last_checkpoint >= ckpt.every_s:
            checkpoint()
            last_checkpoint, saved = ckpt.clock(), True
        if ckpt.stop is not None and step < cfg0.steps and ckpt.stop():
            if ckpt.save is not None and not saved:
                checkpoint()
            raise KeyboardInterrupt

    wall = time.perf_counter() - started
    for i, (res, c) in enumerate(zip(results, configs)):
        res.steps = step if res.error is None and res.pruned_at is None else res.steps
        res.performance = performance(res.tests, c.metric_window) if res.error is None else float("nan")
        res.wall_seconds = prior_wall[i] + wall
        res.compute_seconds = prior_compute[i] + wall / runs
    return results


