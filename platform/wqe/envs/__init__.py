"""The paper's four tasks: two GRL swing-ups (ours, batched) and two gymnasium MuJoCo tasks.

Cart-pole comes twice: ``cartpole`` is GRL's dynamics as the paper ran them, ``cartpole-corrected`` the
textbook physics (docs/method.md, Environments).

The paper used Swimmer-v2 and HalfCheetah-v2 (mujoco-py, MuJoCo 1.5/2.0), which no longer install; we use
gymnasium's ``-v5`` versions on ``mujoco==4.0.1``. v5 has the same observation and action spaces and reward
terms, but newer MuJoCo physics, so absolute returns are not comparable with the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from wqe.envs.grl import GRLSwingupEnv

PENDULUM_ID = "wqe/PendulumSwingup-v0"
#: GRL's cart-pole as the paper ran it (its theta^2 centripetal term): alias ``cartpole``.
CARTPOLE_ID = "wqe/CartPoleSwingupGRL-v0"
#: The same task with the textbook theta_dot^2 term: alias ``cartpole-corrected``. Results never mix with
#: ``cartpole``: runs, ensembles, the dashboard and every export carry the alias.
CARTPOLE_CORRECTED_ID = "wqe/CartPoleSwingupCorrected-v0"
#: Ids of earlier wqe versions and what they ran: ``wqe/CartPoleSwingup-v0`` had the corrected physics.
RENAMED: dict[str, str] = {"wqe/CartPoleSwingup-v0": CARTPOLE_CORRECTED_ID}


@dataclass(frozen=True)
class EnvInfo:
    """What the platform needs to know about a task beyond its gymnasium face."""

    env_id: str
    key: str  # short name used by presets and studies
    episode_steps: int


ENVS: dict[str, EnvInfo] = {
    PENDULUM_ID: EnvInfo(PENDULUM_ID, "pendulum", 100),
    CARTPOLE_ID: EnvInfo(CARTPOLE_ID, "cartpole", 200),
    CARTPOLE_CORRECTED_ID: EnvInfo(CARTPOLE_CORRECTED_ID, "cartpole-corrected", 200),
    "Swimmer-v5": EnvInfo("Swimmer-v5", "swimmer", 1000),
    "HalfCheetah-v5": EnvInfo("HalfCheetah-v5", "halfcheetah", 1000),
}
ALIASES: dict[str, str] = {info.key: env_id for env_id, info in ENVS.items()}


def _register() -> None:
    if PENDULUM_ID not in gym.registry:
        gym.register(PENDULUM_ID, entry_point="wqe.envs.grl:GRLSwingupEnv",
                     kwargs={"task": "pendulum"}, max_episode_steps=100)
    for env_id, dynamics in ((CARTPOLE_ID, "grl"), (CARTPOLE_CORRECTED_ID, "corrected")):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="wqe.envs.grl:GRLSwingupEnv",
                         kwargs={"task": "cartpole", "dynamics": dynamics}, max_episode_steps=200)


_register()


def resolve_env(name: str) -> EnvInfo:
    """Map a gymnasium id or a short alias (pendulum, cartpole, swimmer, halfcheetah) to its EnvInfo."""
    env_id = RENAMED.get(name, ALIASES.get(name, name))
    if env_id not in ENVS:
        known = ", ".join(list(ENVS) + list(ALIASES))
        raise ValueError(f"unknown env {name!r}: choose one of {known}")
    return ENVS[env_id]


def make_env(name: str, **kwargs: object) -> gym.Env:
    """Create one of the paper's tasks by id or alias; extra kwargs go to the environment."""
    env_id = resolve_env(name).env_id
    if "dynamics" in kwargs:  # the physics is part of the task's name, so results of the two never mix
        raise ValueError("the cart-pole dynamics is chosen by the env, not an option: use cartpole (GRL's, "
                         "as the paper ran it) or cartpole-corrected")
    return gym.make(env_id, **kwargs)


#: Options that only shape training episodes; test episodes run without them (GRL randomises the pendulum's
#: start only when not testing: ``PendulumSwingupTask::start``).
TRAIN_ONLY_OPTIONS = frozenset({"random_start"})


def eval_options(options: dict[str, Any]) -> dict[str, Any]:
    """The env options of test episodes: the training options less :data:`TRAIN_ONLY_OPTIONS`."""
    return {k: v for k, v in options.items() if k not in TRAIN_ONLY_OPTIONS}


class VecEnv:
    """R copies of one task stepped together, one per run in a lockstep pack.

    The GRL swing-ups step as one array operation over R (their batched dynamics); MuJoCo tasks as R
    gymnasium instances. Each copy has its own random stream, seeded like a gymnasium env: ``reset`` with a
    seed reseeds that copy, ``None`` keeps its stream. Episodes of every task here have a fixed length, so the
    copies stay in step.
    """

    def __init__(self, name: str, runs: int, **options: Any) -> None:
        self.info = resolve_env(name)
        self.runs = runs
        probe = make_env(self.info.env_id, **options)
        self.observation_space, self.action_space = probe.observation_space, probe.action_space
        if isinstance(probe.unwrapped, GRLSwingupEnv):
            self.batch = probe.unwrapped.make_batch(runs)
            self.envs: list[gym.Env] = []
            self._rngs = [seeding.np_random(None)[0] for _ in range(runs)]
            self.episode_steps = self.batch.p.episode_steps
            probe.close()
        else:
            self.batch = None
            self.envs = [probe] + [make_env(self.info.env_id, **options) for _ in range(runs - 1)]
        self._t = 0

    def reset(self, seeds: Sequence[int | None]) -> np.ndarray:
        """Start a new episode in every copy; returns observations ``[R, obs]`` (float32)."""
        if self.batch is not None:
            for r, seed in enumerate(seeds):
                if seed is not None:
                    self._rngs[r] = seeding.np_random(seed)[0]
            self._t = 0
            return self.batch.reset(self._rngs).astype(np.float32)
        return np.stack([env.reset(seed=s)[0] for env, s in zip(self.envs, seeds)])

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Apply ``[R, act]`` actions; returns observations, raw rewards, terminated and truncated flags ``[R]``."""
        if self.batch is not None:
            obs, rew = self.batch.step(np.asarray(actions, dtype=np.float64))
            self._t += 1
            trunc = np.full(self.runs, self._t >= self.episode_steps)
            return obs.astype(np.float32), np.asarray(rew, dtype=np.float64), np.zeros(self.runs, bool), trunc
        out = [env.step(a) for env, a in zip(self.envs, actions)]
        return (np.stack([o[0] for o in out]), np.array([float(o[1]) for o in out]),
                np.array([bool(o[2]) for o in out]), np.array([bool(o[3]) for o in out]))

    def close(self) -> None:
        """Close every copy."""
        for env in self.envs:
            env.close()
