"""The replay buffer shared by all members of an ensemble: preallocated float32 arrays, uniform sampling.

It stores raw (unscaled) rewards; each member scales them at update time. It keeps termination apart from
time-limit truncation: only a true termination stops bootstrapping, so value targets bootstrap through the
time limit (none of the paper's four tasks terminates, so in practice every transition bootstraps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch


@dataclass
class Batch:
    """A minibatch of transitions per run, each field ``[R, B, ...]``."""

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor
    next_obs: torch.Tensor
    not_done: torch.Tensor  # 0 where the transition terminated, else 1

    def head(self, n: int) -> "Batch":
        """The first n transitions of every run (a uniform sample itself, since rows are drawn independently)."""
        return Batch(self.obs[:, :n], self.act[:, :n], self.rew[:, :n], self.next_obs[:, :n], self.not_done[:, :n])


def replay_bytes(rows: int, obs_dim: int, act_dim: int, runs: int = 1) -> int:
    """Bytes that ``rows`` transitions of each of ``runs`` runs take in a :class:`ReplayBuffer` (observation and
    next observation, action, reward, not-done; all of ``ReplayBuffer.DTYPE``): its full size at ``rows =
    capacity``, without allocating it."""
    return torch.finfo(ReplayBuffer.DTYPE).bits // 8 * runs * rows * (2 * obs_dim + act_dim + 2)


class ReplayBuffer:
    """R runs' ring buffers of ``capacity`` transitions each, in preallocated ``[R, capacity, ...]`` tensors.

    No Python object per transition. Runs in a lockstep pack add one transition each per step, so all rows
    have the same size and position; each run samples with its own generator.
    """

    FIELDS = ("obs", "act", "rew", "next_obs", "not_done")
    #: The type of every field (what :func:`replay_bytes` counts).
    DTYPE = torch.float32

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device | str = "cpu",
                 runs: int = 1) -> None:
        self.capacity, self.runs = int(capacity), int(runs)
        self.device = torch.device(device)
        shape, dtype = (self.runs, self.capacity), self.DTYPE
        self.obs = torch.empty(*shape, obs_dim, dtype=dtype, device=self.device)
        self.next_obs = torch.empty(*shape, obs_dim, dtype=dtype, device=self.device)
        self.act = torch.empty(*shape, act_dim, dtype=dtype, device=self.device)
        self.rew = torch.empty(*shape, dtype=dtype, device=self.device)
        self.not_done = torch.empty(*shape, dtype=dtype, device=self.device)
        self._rows = torch.arange(self.runs, device=self.device).reshape(-1, 1)
        self.size = 0
        self.pos = 0

    def __len__(self) -> int:
        return self.size

    def nbytes(self) -> int:
        """Bytes held by the preallocated arrays."""
        return sum(t.element_size() * t.nelement() for t in (self.obs, self.next_obs, self.act, self.rew, self.not_done))

    def add(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray | float, next_obs: np.ndarray,
            terminated: np.ndarray | bool) -> None:
        """Store one transition per run (``[R, ...]``, or unbatched for one run); raw rewards; ``terminated``
        means a true terminal state, not a time limit."""
        i, r = self.pos, self.runs
        self.obs[:, i] = torch.as_tensor(np.asarray(obs), dtype=torch.float32).reshape(r, -1)
        self.act[:, i] = torch.as_tensor(np.asarray(act), dtype=torch.float32).reshape(r, -1)
        self.next_obs[:, i] = torch.as_tensor(np.asarray(next_obs), dtype=torch.float32).reshape(r, -1)
        self.rew[:, i] = torch.as_tensor(np.asarray(rew, dtype=np.float64).reshape(r), dtype=torch.float32)
        self.not_done[:, i] = torch.as_tensor(~np.asarray(terminated, dtype=bool).reshape(r), dtype=torch.float32)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def keep(self, rows: Sequence[int]) -> None:
        """Keep only the runs ``rows`` (in this order): the others' rows are freed (runs that left the pack)."""
        idx = torch.as_tensor(list(rows), dtype=torch.int64, device=self.device)
        for k in self.FIELDS:
            setattr(self, k, getattr(self, k).index_select(0, idx))
        self.runs = len(idx)
        self._rows = torch.arange(self.runs, device=self.device).reshape(-1, 1)

    def sample(self, n: int, gens: torch.Generator | Sequence[torch.Generator]) -> Batch:
        """n transitions per run, drawn uniformly with replacement with that run's generator: ``[R, n, ...]``."""
        gens = [gens] if isinstance(gens, torch.Generator) else list(gens)
        return self.sample_sizes([n] * self.runs, gens)

    def run_state(self, r: int) -> dict[str, Any]:
        """Run r's stored transitions (only the filled slots) and the ring's position, for a checkpoint."""
        n = self.size
        return {"size": n, "pos": self.pos, "capacity": self.capacity,
                **{k: getattr(self, k)[r, :n].cpu().clone() for k in self.FIELDS}}

    def load_run_state(self, r: int, state: dict[str, Any]) -> None:
        """Put run r's saved transitions back. The runs of a pack share size and position, so they must agree."""
        if state["capacity"] != self.capacity:
            raise ValueError(f"checkpoint's replay capacity {state['capacity']} differs from {self.capacity}")
        n = int(state["size"])
        for k in self.FIELDS:
            getattr(self, k)[r, :n] = state[k].to(self.device)
        self.size, self.pos = n, int(state["pos"])

    def sample_sizes(self, sizes: Sequence[int], gens: Sequence[torch.Generator]) -> Batch:
        """``sizes[r]`` transitions of run r, drawn as :meth:`sample` draws them (``sizes[r] = 0``: none, its
        generator untouched), in ``[R, max(sizes), ...]``; a run's rows past its size repeat its first slot and
        are not to be read."""
        if len(gens) != self.runs or len(sizes) != self.runs:
            raise ValueError(f"{len(gens)} generators and {len(sizes)} sizes for {self.runs} runs")
        width = max(sizes)
        idx = torch.zeros(self.runs, width, dtype=torch.int64)
        for r, (n, g) in enumerate(zip(sizes, gens)):
            if n:
                idx[r, :n] = torch.randint(0, self.size, (n,), generator=g)
        idx, rows = idx.to(self.device), self._rows
        return Batch(self.obs[rows, idx], self.act[rows, idx], self.rew[rows, idx], self.next_obs[rows, idx],
                     self.not_done[rows, idx])


class OUNoise:
    """Ornstein-Uhlenbeck exploration noise, independent per action dimension, in action units.

    ``x <- x - theta * x + sigma * N(0, 1)`` per step (the discrete form GRL and the authors used, theta 0.15,
    sigma 1), reset to 0 at each episode start.
    """

    def __init__(self, act_dim: int, theta: float, sigma: float, rng: np.random.Generator) -> None:
        self.theta, self.sigma, self.rng = theta, sigma, rng
        self.x = np.zeros(act_dim)

    def reset(self) -> None:
        """Restart the process at zero (episode start)."""
        self.x[:] = 0.0

    def sample(self, theta: float | None = None, sigma: float | None = None) -> np.ndarray:
        """Advance one step and return the noise; theta/sigma override the defaults for this step."""
        th = self.theta if theta is None else theta
        sg = self.sigma if sigma is None else sigma
        self.x = self.x - th * self.x + sg * self.rng.standard_normal(self.x.shape)
        return self.x.copy()

    def state(self) -> dict[str, Any]:
        """The process's value and its random stream, for a checkpoint."""
        return {"x": self.x.copy(), "rng": self.rng.bit_generator.state}

    def load_state(self, state: dict[str, Any]) -> None:
        """Put a saved value and stream back."""
        self.x = np.array(state["x"], dtype=np.float64)
        self.rng.bit_generator.state = state["rng"]
