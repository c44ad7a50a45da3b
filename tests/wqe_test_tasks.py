"""Tiny gymnasium tasks for the tests: importing this module registers them (as a user's module would).

- ``WqeTest/RandomStop-v0``: terminates at random steps (when a random walk crosses 1), truncated at 30 steps;
  the observation carries the time and the walk, so a stored transition shows whether it ended or was cut.
  Asymmetric action bounds.
- ``WqeTest/Flaky-v0``: raises on its 40th step (option ``fail_at``) if its first reset had a seed = 1 mod 4.
- ``WqeTest/DictObs-v0``, ``WqeTest/Unbounded-v0``, ``WqeTest/Matrix-v0``: spaces wqe does not support;
  ``WqeTest/NoLimit-v0``: no time limit.
"""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

LIMIT = 30


class RandomStop(gym.Env):
    """obs = [t / LIMIT, x, a_0]: x grows by U(0, speed) * (1 + a_0) / 2 per step; it terminates at x >= 1."""

    def __init__(self, speed: float = 0.3) -> None:
        self.speed = speed
        self.observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.action_space = spaces.Box(np.array([0.0, -1.0], np.float32), np.array([2.0, 3.0], np.float32))
        self.t, self.x = 0, 0.0

    def _obs(self, a0: float = 0.0) -> np.ndarray:
        return np.array([self.t / LIMIT, self.x, a0])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.x = 0, 0.0
        return self._obs(), {}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        assert self.action_space.contains(a.astype(np.float32)), a
        self.t += 1
        self.x += float(self.np_random.uniform(0.0, self.speed)) * (1.0 + a[0]) / 2.0
        reward = -float((a[0] - 1.5) ** 2 + (a[1] - 2.5) ** 2)
        return self._obs(float(a[0])), reward, self.x >= 1.0, False, {}


class Flaky(RandomStop):
    """RandomStop whose copies seeded 1 mod 4 raise on their ``fail_at``-th step (a task with a bug)."""

    def __init__(self, fail_at: int = 40) -> None:
        super().__init__()
        self.first_seed, self.lifetime, self.fail_at = None, 0, fail_at

    def reset(self, *, seed=None, options=None):
        if self.first_seed is None:
            self.first_seed = seed
        return super().reset(seed=seed, options=options)

    def step(self, action):
        self.lifetime += 1
        if self.lifetime == self.fail_at and self.first_seed is not None and self.first_seed % 4 == 1:
            raise RuntimeError("sensor died")
        return super().step(action)


class DictObs(RandomStop):
    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Dict({"x": spaces.Box(-1.0, 1.0, (1,))})


class Unbounded(RandomStop):
    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)


class Matrix(RandomStop):
    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.Box(-1.0, 1.0, (2, 2), np.float32)


for _name, _cls in (("RandomStop", RandomStop), ("Flaky", Flaky), ("DictObs", DictObs), ("Unbounded", Unbounded),
                    ("Matrix", Matrix)):
    if f"WqeTest/{_name}-v0" not in gym.registry:
        gym.register(f"WqeTest/{_name}-v0", entry_point=f"{__name__}:{_cls.__name__}", max_episode_steps=LIMIT)
if "WqeTest/NoLimit-v0" not in gym.registry:  # may never end a test episode
    gym.register("WqeTest/NoLimit-v0", entry_point=f"{__name__}:RandomStop")
