"""The GRL swing-up tasks of the paper (Section 4), with batched dynamics.

Constants, equations, integration and rewards follow GRL (``wcaarls/grl``; docs/upstream-code.md, section
"GRL's tasks", gives the permalinks). The physics works on arrays of shape ``[R, state_dim]`` so that R
environments step in one array operation; :class:`GRLSwingupEnv` is the thin gymnasium face (R = 1).

Angles: the physical state measures theta from upright (0 = up, pi = hanging down). Observations use GRL's
observed angle ``phi = theta + pi`` (0 when hanging, pi when upright), as the authors' wrapper did, in
trigonometric form.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Literal, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

Derivative = Callable[[np.ndarray, np.ndarray], np.ndarray]


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap an angle to (-pi, pi] (0 = upright)."""
    a = np.mod(theta + np.pi, 2 * np.pi) - np.pi
    return np.where(a == -np.pi, np.pi, a)


def rk4(f: Derivative, x: np.ndarray, u: np.ndarray, dt: float, substeps: int) -> np.ndarray:
    """Classic 4th-order Runge-Kutta over ``substeps`` equal sub-steps of a control step ``dt`` (u held)."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + 0.5 * h * k1, u)
        k3 = f(x + 0.5 * h * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@dataclass(frozen=True)
class PendulumParams:
    """GRL's DC-motor pendulum (``base/src/environments/pendulum.cpp``)."""

    J: float = 1.91e-4
    m: float = 0.055
    g: float = 9.81
    l: float = 0.042
    b: float = 3e-6
    K: float = 0.0536
    R: float = 9.5
    max_voltage: float = 3.0
    dt: float = 0.03
    substeps: int = 5
    episode_steps: int = 100  # timeout 2.99 s at 0.03 s per step


def pendulum_derivative(p: PendulumParams, friction: bool = True, input_on: bool = True) -> Derivative:
    """d/dt [theta, theta_dot] = [theta_dot, (m g l sin(theta) - b w - K^2/R w + K/R u) / J]."""
    damping = (p.b + p.K**2 / p.R) if friction else 0.0
    gain = (p.K / p.R) if input_on else 0.0

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        th, w = x[..., 0], x[..., 1]
        acc = (p.m * p.g * p.l * np.sin(th) - damping * w + gain * u[..., 0]) / p.J
        return np.stack([w, acc], axis=-1)

    return f


def pendulum_energy(p: PendulumParams, x: np.ndarray) -> np.ndarray:
    """Mechanical energy 0.5 J w^2 + m g l cos(theta) (theta from upright); conserved without friction/input."""
    return 0.5 * p.J * x[..., 1] ** 2 + p.m * p.g * p.l * np.cos(x[..., 0])


def pendulum_reward(p: PendulumParams, next_x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """GRL: -5 a^2 - 0.1 w'^2 - u^2, a = next angle wrapped from upright, u = applied (clipped) voltage."""
    a = wrap_angle(next_x[..., 0])
    return -5.0 * a**2 - 0.1 * next_x[..., 1] ** 2 - 1.0 * u[..., 0] ** 2


@dataclass(frozen=True)
class CartPoleParams:
    """GRL's cart-pole (``base/src/environments/cart_pole.cpp``): Barto/Sutton equations, end stop at 2.4 m."""

    g: float = 9.8
    m_cart: float = 1.0
    m_pole: float = 0.1
    l: float = 0.5  # half length
    max_force: float = 15.0
    end_stop: float = 2.4
    dt: float = 0.05
    substeps: int = 5
    episode_steps: int = 200  # timeout 9.99 s at 0.05 s per step
    start_noise: float = 0.1  # theta = pi + U[-0.05, 0.05)


CartPoleDynamics = Literal["grl", "corrected"]


def cartpole_derivative(p: CartPoleParams, dynamics: CartPoleDynamics = "grl") -> Derivative:
    """d/dt [x, theta, x_dot, theta_dot] of the Barto/Sutton cart-pole with GRL's end stop.

    ``dynamics = "grl"`` is GRL's ``cart_pole.cpp`` as the paper ran it: with the end stop on, its code reads
    theta where theta_dot is meant, so the centripetal term is ``m_p l theta^2 sin(theta)``. ``"corrected"``
    uses the textbook ``theta_dot^2``. The two are different tasks (``cartpole`` and ``cartpole-corrected``).
    """
    if dynamics not in ("grl", "corrected"):
        raise ValueError(f"unknown cart-pole dynamics {dynamics!r}: choose grl or corrected")
    M = p.m_cart + p.m_pole
    pml = p.m_pole * p.l

    def f(s: np.ndarray, u: np.ndarray) -> np.ndarray:
        x, th, xd, thd = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
        sin, cos = np.sin(th), np.cos(th)
        centripetal = th * th if dynamics == "grl" else thd * thd
        temp = (u[..., 0] + pml * centripetal * sin) / M
        thdd = (p.g * sin - cos * temp) / (p.l * (4.0 / 3.0 - p.m_pole * cos * cos / M))
        xdd = temp - pml * thdd * cos / M
        # GRL's end stop: only while the cart is beyond |x| > 2.4 *and moving outward* does its position stop
        # changing and its outward acceleration vanish; a cart beyond the stop that moves back inward follows
        # the free equations. The velocity state itself is left as it is (GRL cannot reset it in the EOM).
        right = (x > p.end_stop) & (xd > 0)
        left = (x < -p.end_stop) & (xd < 0)
        dx = np.where(right | left, 0.0, xd)
        xdd = np.where((right & (xdd > 0)) | (left & (xdd < 0)), 0.0, xdd)
        return np.stack([dx, thd, xdd, thdd], axis=-1)

    return f


def cartpole_reward(p: CartPoleParams, next_s: np.ndarray) -> np.ndarray:
    """GRL potential of the next state: -2 x^2 - 0.1 x_dot^2 - a^2 - 0.1 theta_dot^2 (no action cost)."""
    a = wrap_angle(next_s[..., 1])
    return -2.0 * next_s[..., 0] ** 2 - 0.1 * next_s[..., 2] ** 2 - a**2 - 0.1 * next_s[..., 3] ** 2


def _uniform(rng: np.random.Generator | Sequence[np.random.Generator], n: int) -> np.ndarray:
    """n uniform draws in [0, 1): from one generator, or one draw from each of n generators."""
    if isinstance(rng, np.random.Generator):
        return rng.random(n)
    if len(rng) != n:
        raise ValueError(f"{len(rng)} generators for {n} rows")
    return np.array([g.random() for g in rng])


class BatchPendulum:
    """R pendulum swing-ups stepped as one array operation; state ``[R, 2] = [theta, theta_dot]``."""

    obs_dim = 3
    act_dim = 1

    def __init__(self, n: int, params: PendulumParams | None = None, random_start: bool = False) -> None:
        self.p = params or PendulumParams()
        self.n = n
        self.random_start = random_start
        self.action_high = np.array([self.p.max_voltage])
        self.f = pendulum_derivative(self.p)
        self.state = np.zeros((n, 2))

    def __getstate__(self) -> dict:
        return {k: v for k, v in vars(self).items() if k != "f"}  # the derivative is rebuilt from the params

    def __setstate__(self, state: dict) -> None:
        vars(self).update(state)
        self.f = pendulum_derivative(self.p)

    def reset(self, rng: np.random.Generator | Sequence[np.random.Generator]) -> np.ndarray:
        """Start hanging down at rest (paper); ``random_start`` draws theta uniformly (GRL training).

        ``rng`` is one generator for all rows, or one per row (independent runs)."""
        theta = np.full(self.n, np.pi)
        if self.random_start:
            theta = np.pi + _uniform(rng, self.n) * 2 * np.pi
        self.state = np.stack([theta, np.zeros(self.n)], axis=-1)
        return self.observe(self.state)

    def observe(self, state: np.ndarray) -> np.ndarray:
        """[cos phi, sin phi, theta_dot] with phi = theta + pi (GRL's observed angle)."""
        phi = state[..., 0] + np.pi
        return np.stack([np.cos(phi), np.sin(phi), state[..., 1]], axis=-1)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply ``[R, 1]`` voltages (clipped to +-3 V); return (observation, reward)."""
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n, 1), -self.p.max_voltage, self.p.max_voltage)
        self.state = rk4(self.f, self.state, u, self.p.dt, self.p.substeps)
        return self.observe(self.state), pendulum_reward(self.p, self.state, u)


class BatchCartPole:
    """R cart-pole swing-ups stepped as one array operation; state ``[R, 4] = [x, theta, x_dot, theta_dot]``."""

    obs_dim = 5
    act_dim = 1

    def __init__(self, n: int, params: CartPoleParams | None = None, dynamics: CartPoleDynamics = "grl") -> None:
        self.p = params or CartPoleParams()
        self.n = n
        self.dynamics = dynamics
        self.action_high = np.array([self.p.max_force])
        self.f = cartpole_derivative(self.p, dynamics)
        self.state = np.zeros((n, 4))

    def __getstate__(self) -> dict:
        return {k: v for k, v in vars(self).items() if k != "f"}  # the derivative is rebuilt from the params

    def __setstate__(self, state: dict) -> None:
        vars(self).update(state)
        self.f = cartpole_derivative(self.p, self.dynamics)

    def reset(self, rng: np.random.Generator | Sequence[np.random.Generator]) -> np.ndarray:
        """x = 0, theta = pi + U[-0.05, 0.05), velocities 0 (GRL, train and test alike); one rng or one per row."""
        theta = np.pi + _uniform(rng, self.n) * self.p.start_noise - self.p.start_noise / 2
        self.state = np.stack([np.zeros(self.n), theta, np.zeros(self.n), np.zeros(self.n)], axis=-1)
        return self.observe(self.state)

    def observe(self, state: np.ndarray) -> np.ndarray:
        """[x, cos phi, sin phi, x_dot, theta_dot] with phi = theta + pi."""
        phi = state[..., 1] + np.pi
        return np.stack([state[..., 0], np.cos(phi), np.sin(phi), state[..., 2], state[..., 3]], axis=-1)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply ``[R, 1]`` forces (clipped to +-15 N); return (observation, reward)."""
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n, 1), -self.p.max_force, self.p.max_force)
        self.state = rk4(self.f, self.state, u, self.p.dt, self.p.substeps)
        return self.observe(self.state), cartpole_reward(self.p, self.state)


class GRLSwingupEnv(gym.Env):
    """Gymnasium face over one batched GRL task. Episodes end only by truncation at the time limit."""

    metadata = {"render_modes": []}

    def __init__(self, task: str = "pendulum", **options: Any) -> None:
        if task not in ("pendulum", "cartpole"):
            raise ValueError(f"unknown GRL task {task!r}: choose pendulum or cartpole")
        self.task, self.options = task, dict(options)
        self.batch = self.make_batch(1)
        self.max_episode_steps = self.batch.p.episode_steps
        high = self.batch.action_high.astype(np.float32)
        self.action_space = spaces.Box(-high, high, dtype=np.float32)
        if task == "pendulum":
            obs_high = np.array([1.0, 1.0, np.inf], dtype=np.float32)
        else:
            obs_high = np.array([np.inf, 1.0, 1.0, np.inf, np.inf], dtype=np.float32)
        self.observation_space = spaces.Box(-obs_high, obs_high, dtype=np.float32)
        self._t = 0

    def make_batch(self, n: int) -> BatchPendulum | BatchCartPole:
        """``n`` copies of this task's batched dynamics, with this env's options (the vector env's rows)."""
        try:
            if self.task == "pendulum":
                return BatchPendulum(n, **self.options)
            return BatchCartPole(n, **self.options)
        except TypeError as err:  # an unknown option: say which task takes what
            raise TypeError(f"bad option for the GRL {self.task} task: {err}") from None

    @property
    def state(self) -> np.ndarray:
        """The physical state, theta measured from upright."""
        return self.batch.state[0].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._t = 0
        obs = self.batch.reset(self.np_random)
        return obs[0].astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward = self.batch.step(np.asarray(action, dtype=np.float64).reshape(1, -1))
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        return obs[0].astype(np.float32), float(reward[0]), False, truncated, {}
