"""Training one ensemble on one task: the loop of paper Section 3.2, readable top to bottom.

Choices where the paper is silent (``authors-code.md`` gives what the authors' code did):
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
- Training runs whole episodes until at least ``steps`` training steps are done.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from wqe.envs import make_env, resolve_env
from wqe.rl.config import MemberConfig, TrainConfig
from wqe.rl.ensemble import Ensemble
from wqe.rl.replay import OUNoise, ReplayBuffer


@dataclass
class TestPoint:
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
    tests: list[TestPoint] = field(default_factory=list)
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

    def on_test(self, point: TestPoint) -> None: ...


def performance(tests: list[TestPoint], window: int) -> float:
    """Mean return of the last ``window`` tests after step 0 (the step-0 test only if it is alone)."""
    later = [t.ret for t in tests if t.step > 0] or [t.ret for t in tests]
    return float(np.mean(later[-window:])) if later else float("nan")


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
          callback: Callback | None = None) -> RunResult:
    """Train one ensemble as ``config`` says and return its curves and performance."""
    flushed = denormals_flushed()
    torch.set_flush_denormal(True)  # Adam moments of dead ReLUs go subnormal; flushing gave 1.35-1.7x here
    try:
        return _train(config, members, device, callback)
    finally:
        torch.set_flush_denormal(flushed)  # the processor flag is global: leave the caller's setting as it was


def denormals_flushed() -> bool:
    """Whether this thread currently flushes subnormal floats to zero."""
    tiny = torch.tensor([1e-30], dtype=torch.float32)
    return bool((tiny * 1e-10).item() == 0.0)


def _train(config: TrainConfig, members: list[MemberConfig], device: str, callback: Callback | None) -> RunResult:
    dev = resolve_device(device)
    info = resolve_env(config.env)
    seeds = np.random.SeedSequence(config.seed).spawn(6)
    s_init, s_replay, s_noise, s_policy, s_env, s_eval = (int(s.generate_state(1, np.uint64)[0] >> 1) for s in seeds)

    env = make_env(info.env_id, **config.env_options)
    eval_env = make_env(info.env_id, **config.env_options)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    low = env.action_space.low.astype(np.float64)
    high = env.action_space.high.astype(np.float64)

    ens = Ensemble(members, obs_dim, act_dim, high, strategy=config.aggregation, weight_lr=config.weight_lr,
                   td_units=config.td_units, seed=s_init, device=dev)
    buffer = ReplayBuffer(max(m.memory_size for m in members), obs_dim, act_dim, device=dev)
    replay_gen = torch.Generator().manual_seed(s_replay)
    policy_rng = np.random.default_rng(s_policy)
    noise = OUNoise(act_dim, float(np.mean([m.ou_theta for m in members])),
                    float(np.mean([m.ou_sigma for m in members])), np.random.default_rng(s_noise))
    observation_steps = max(m.observation_steps for m in members)

    result = RunResult(config=config.model_dump(), members=[m.model_dump() for m in members])
    started = time.perf_counter()

    def test(step: int, episode: int, seed: int | None) -> None:
        obs, _ = eval_env.reset(seed=seed)
        ret, choices, done = 0.0, [0] * ens.n, False
        while not done:
            a, k = ens.act(obs)
            choices[k] += 1
            obs, r, terminated, truncated, _ = eval_env.step(np.clip(a, low, high).astype(np.float32))
            ret += float(r)
            done = terminated or truncated
        point = TestPoint(step, episode, ret, ens.weights().tolist(), choices, ens.pop_mean_abs_td())
        result.tests.append(point)
        if callback:
            callback.on_test(point)

    test(0, 0, s_eval)
    step, episode = 0, 0
    obs, _ = env.reset(seed=s_env)
    while step < config.steps:
        noise.reset()
        actor = episode % ens.n
        ret, done = 0.0, False
        while not done:
            if len(buffer) < observation_steps:
                a = policy_rng.uniform(low, high)
            else:
                if config.mode == "online":
                    a, _ = ens.act(obs)
                    n = noise.sample()
                else:
                    a = ens.member_action(obs, actor)
                    n = noise.sample(members[actor].ou_theta, members[actor].ou_sigma)
                a = np.clip(a + n, low, high)
            next_obs, r, terminated, truncated, _ = env.step(a.astype(np.float32))
            buffer.add(obs, a, r, next_obs, terminated)
            obs = next_obs
            ret += float(r)
            step += 1
            done = terminated or truncated
            if len(buffer) >= observation_steps:
                ens.train_step(buffer, replay_gen)
        episode += 1
        obs, _ = env.reset()
        rec = EpisodeRecord(episode, step, ret)
        result.episodes.append(rec)
        if callback:
            callback.on_episode(rec)
        if episode % config.test_interval == 0:
            test(step, episode, None)

    result.steps = step
    result.performance = performance(result.tests, config.metric_window)
    result.wall_seconds = time.perf_counter() - started
    env.close()
    eval_env.close()
    return result
