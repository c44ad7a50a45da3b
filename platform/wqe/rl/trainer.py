"""Training one ensemble on one task: the loop of paper Section 3.2, readable top to bottom.

Choices where the paper is silent (docs/method.md lists them with what the authors' code did):
- ``steps`` counts training environment steps; greedy test episodes come on top and are not stored.
- A test episode (greedy ensemble action, no noise, separate env instance) runs before training (step 0, the
  untrained policy) and after every ``test_interval`` training episodes. The performance is the mean return
  of the last ``metric_window`` tests after step 0 (the step-0 test counts only if it is the only one).
- The first ``observation_steps`` transitions (the largest over members) come from a uniformly random policy
  and nothing trains before them. Afterwards exploration is OU noise added to the acting action, then clipped
  to the action bounds before the env step and before storing. The OU parameters are the acting member's in
  alternate mode and the members' mean in online mode (every preset gives them all theta 0.15, sigma 1).
- Alternate mode: member ``k = e mod n`` acts for the whole training episode number ``e`` (0-based, test
  episodes excluded, so every member gets equal turns, unlike the authors' code).
- Online mode: the ensemble acts (Eq. 9), except that with probability ``member_epsilon`` per training step
  (after the random phase) a uniformly chosen member's actor acts instead, as in the authors' code (0.05 in
  the reproduction specs, 0 by default); the OU noise is added either way.
- Training runs whole episodes until at least ``steps`` training steps are done.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from wqe.envs import VecEnv, eval_options, resolve_env
from wqe.measure import performance
from wqe.rl.config import PER_RUN_FIELDS, MemberConfig, TrainConfig
from wqe.rl.ensemble import EnsemblePack, Layout, shape_key
from wqe.rl.replay import OUNoise, ReplayBuffer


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
    steps: int = 0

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
    """Receives progress as the run goes (the CLI's progress bar, a study's store writer)."""

    def on_episode(self, rec: EpisodeRecord) -> None: ...

    def on_test(self, point: TestRecord) -> None: ...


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
    :data:`~wqe.rl.config.PER_RUN_FIELDS` (task, length, test schedule), and the member shapes.

    Seeds, aggregation, mode, W settings and every member hyperparameter that is not a shape may differ.
    """
    shared = {k: v for k, v in config.model_dump().items() if k not in PER_RUN_FIELDS}
    shared["env"] = resolve_env(config.env).env_id  # an alias and its id are one task
    return (repr(sorted(shared.items())), tuple(shape_key(m) for m in members),
            max(m.observation_steps for m in members), max(m.memory_size for m in members))


def train(config: TrainConfig, members: list[MemberConfig], device: str = "auto",
          callback: Callback | None = None, layout: Layout = "group") -> RunResult:
    """Train one ensemble as ``config`` says and return its curves and performance."""
    return train_runs([config], [members], device, [callback], layout)[0]


def train_runs(configs: Sequence[TrainConfig], members: Sequence[Sequence[MemberConfig]], device: str = "auto",
               callbacks: Sequence[Callback | None] | None = None, layout: Layout = "group") -> list[RunResult]:
    """Train R runs in lockstep in this process (one pack); returns each run's result, in order.

    Every run keeps its own random streams, replay buffer, noise, W and aggregation, so its numbers do not
    depend on which runs share the pack beyond float rounding. The runs must agree on :func:`pack_key`.
    """
    if not configs or len(configs) != len(members):
        raise ValueError("one member list per run config, and at least one run")
    keys = {pack_key(c, m) for c, m in zip(configs, members)}
    if len(keys) > 1:
        raise ValueError("runs packed together need the same env, steps, test interval, member shapes, "
                         "observation steps and memory size")
    flushed = denormals_flushed()
    torch.set_flush_denormal(True)  # Adam moments of dead ReLUs go subnormal; flushing gave 1.35-1.7x here
    try:
        return _train(list(configs), [list(m) for m in members], device,
                      list(callbacks) if callbacks is not None else [None] * len(configs), layout)
    finally:
        torch.set_flush_denormal(flushed)  # the processor flag is global: leave the caller's setting as it was


def denormals_flushed() -> bool:
    """Whether this thread currently flushes subnormal floats to zero."""
    tiny = torch.tensor([1e-30], dtype=torch.float32)
    return bool((tiny * 1e-10).item() == 0.0)


def _stream_seeds(seed: int) -> list[int]:
    # Seven independent streams per run: init, replay, noise, random policy, train env, test env, and the
    # online-mode member epsilon. SeedSequence children depend only on their index, so the seventh (added
    # later) left the first six as they were.
    return [int(s.generate_state(1, np.uint64)[0] >> 1) for s in np.random.SeedSequence(seed).spawn(7)]


def _train(configs: list[TrainConfig], members: list[list[MemberConfig]], device: str,
           callbacks: list[Callback | None], layout: Layout) -> list[RunResult]:
    dev = resolve_device(device)
    cfg0, runs = configs[0], len(configs)
    info = resolve_env(cfg0.env)
    s_init, s_replay, s_noise, s_policy, s_env, s_eval, s_eps = zip(*(_stream_seeds(c.seed) for c in configs))

    env = VecEnv(info.env_id, runs, **cfg0.env_options)
    eval_env = VecEnv(info.env_id, runs, **eval_options(cfg0.env_options))  # e.g. no random starts
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    low = env.action_space.low.astype(np.float64)
    high = env.action_space.high.astype(np.float64)

    pack = EnsemblePack(members, obs_dim, act_dim, high, [c.aggregation for c in configs],
                        [c.weight_lr for c in configs], [c.td_units for c in configs], s_init, dev, layout)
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
    started = time.perf_counter()

    def test(step: int, episode: int, seeds: list[int | None]) -> None:
        obs = eval_env.reset(seeds)
        ret, choices, done = np.zeros(runs), np.zeros((runs, n), dtype=np.int64), False
        while not done:
            a, k = pack.act(obs)
            choices[np.arange(runs), k] += 1
            obs, r, terminated, truncated = eval_env.step(np.clip(a, low, high).astype(np.float32))
            ret += r
            done = _lockstep_done(terminated, truncated)
        weights, tds = pack.weights(), pack.pop_mean_abs_td()
        for i in range(runs):
            point = TestRecord(step, episode, float(ret[i]), weights[i].tolist(), choices[i].tolist(), tds[i])
            results[i].tests.append(point)
            if callbacks[i]:
                callbacks[i].on_test(point)

    test(0, 0, list(s_eval))
    step, episode = 0, 0
    obs = env.reset(list(s_env))
    while step < cfg0.steps:
        for noise in noises:
            noise.reset()
        actor = episode % n
        ret, done = np.zeros(runs), False
        while not done:
            if len(buffer) < observation_steps:
                a = np.stack([rng.uniform(low, high) for rng in policy_rngs])
            else:
                if online.all():
                    a = pack.act(obs, explore_members())[0]
                elif not online.any():
                    a = pack.member_actions(obs, [actor] * runs)
                else:
                    a = np.where(online[:, None], pack.act(obs, explore_members())[0],
                                 pack.member_actions(obs, [actor] * runs))
                noise = np.stack([nz.sample() if on else nz.sample(ms[actor].ou_theta, ms[actor].ou_sigma)
                                  for nz, on, ms in zip(noises, online, members)])
                a = np.clip(a + noise, low, high)
            next_obs, r, terminated, truncated = env.step(a.astype(np.float32))
            buffer.add(obs, a, r, next_obs, terminated)
            obs = next_obs
            ret += r
            step += 1
            done = _lockstep_done(terminated, truncated)
            if len(buffer) >= observation_steps:
                pack.train_step(buffer, replay_gens)
        episode += 1
        obs = env.reset([None] * runs)
        for i in range(runs):
            rec = EpisodeRecord(episode, step, float(ret[i]))
            results[i].episodes.append(rec)
            if callbacks[i]:
                callbacks[i].on_episode(rec)
        if episode % cfg0.test_interval == 0:
            test(step, episode, [None] * runs)

    wall = time.perf_counter() - started
    for res, c in zip(results, configs):
        res.steps = step
        res.performance = performance(res.tests, c.metric_window)
        res.wall_seconds = wall
    env.close()
    eval_env.close()
    return results


def _lockstep_done(terminated: np.ndarray, truncated: np.ndarray) -> bool:
    # Every task here ends episodes by time limit only, so the runs of a pack end them together.
    done = terminated | truncated
    if done.any() and not done.all():
        raise RuntimeError("runs of one pack ended an episode at different steps; lockstep packing needs "
                           "fixed-length episodes")
    return bool(done.all())
