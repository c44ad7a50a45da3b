"""The paper's four tasks: two GRL swing-ups (ours, batched) and two gymnasium MuJoCo tasks.

The paper used Swimmer-v2 and HalfCheetah-v2 (mujoco-py, MuJoCo 1.5/2.0), which no longer install; we use
gymnasium's ``-v5`` versions on ``mujoco==4.0.1``. v5 has the same observation and action spaces and reward
terms, but newer MuJoCo physics, so absolute returns are not comparable with the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym

PENDULUM_ID = "wqe/PendulumSwingup-v0"
CARTPOLE_ID = "wqe/CartPoleSwingup-v0"


@dataclass(frozen=True)
class EnvInfo:
    """What the platform needs to know about a task beyond its gymnasium face."""

    env_id: str
    key: str  # short name used by presets and studies
    episode_steps: int


ENVS: dict[str, EnvInfo] = {
    PENDULUM_ID: EnvInfo(PENDULUM_ID, "pendulum", 100),
    CARTPOLE_ID: EnvInfo(CARTPOLE_ID, "cartpole", 200),
    "Swimmer-v5": EnvInfo("Swimmer-v5", "swimmer", 1000),
    "HalfCheetah-v5": EnvInfo("HalfCheetah-v5", "halfcheetah", 1000),
}
ALIASES: dict[str, str] = {info.key: env_id for env_id, info in ENVS.items()}


def _register() -> None:
    if PENDULUM_ID not in gym.registry:
        gym.register(PENDULUM_ID, entry_point="wqe.envs.grl:GRLSwingupEnv",
                     kwargs={"task": "pendulum"}, max_episode_steps=100)
    if CARTPOLE_ID not in gym.registry:
        gym.register(CARTPOLE_ID, entry_point="wqe.envs.grl:GRLSwingupEnv",
                     kwargs={"task": "cartpole"}, max_episode_steps=200)


_register()


def resolve_env(name: str) -> EnvInfo:
    """Map a gymnasium id or a short alias (pendulum, cartpole, swimmer, halfcheetah) to its EnvInfo."""
    env_id = ALIASES.get(name, name)
    if env_id not in ENVS:
        known = ", ".join(list(ENVS) + list(ALIASES))
        raise ValueError(f"unknown env {name!r}: choose one of {known}")
    return ENVS[env_id]


def make_env(name: str, **kwargs: object) -> gym.Env:
    """Create one of the paper's tasks by id or alias; extra kwargs go to the environment."""
    return gym.make(resolve_env(name).env_id, **kwargs)
