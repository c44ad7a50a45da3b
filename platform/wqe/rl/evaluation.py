"""Greedy test episodes of a pack's runs: the ensemble's action (Eq. 9), no noise, nothing stored.

Every run has its own test env copy, stepped only while that run tests (runs of a pack test at their own
times when episodes vary). A test point records the episode's return, the run's W, how often each actor was
chosen, and each critic's mean |TD error| since the run's last test (docs/method.md, "Evaluation").
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from wqe.rl.ensemble import EnsemblePack
from wqe.rl.records import TestRecord

__all__ = ["GreedyTests"]


class GreedyTests:
    """The test episodes of the runs of ``pack``, each on its env copy ``envs[i]`` (reset with ``seeds[i]`` the
    first time), actions clipped to the box ``[low, high]``."""

    def __init__(self, pack: EnsemblePack, envs: Sequence[Any], seeds: Sequence[int], obs_dim: int,
                 low: np.ndarray, high: np.ndarray) -> None:
        self.pack, self.envs, self.seeds, self.obs_dim = pack, list(envs), list(seeds), obs_dim
        self.low, self.high = low, high

    def keep(self, rows: Sequence[int]) -> None:
        """Keep only the test env copies of the runs ``rows`` (in this order), as the pack keeps those runs."""
        self.envs, self.seeds = [self.envs[r] for r in rows], [self.seeds[r] for r in rows]

    def run(self, step: int, episodes: np.ndarray, rows: list[int],
            first: bool = False) -> tuple[list[tuple[int, TestRecord]], dict[int, str]]:
        """One test episode of each run in ``rows`` (runs still training), at training step ``step`` after
        ``episodes[i]`` training episodes. Returns the test points of the runs whose task did not fail, as
        (run, point), and the first error of each run whose task failed (their points are not made)."""
        runs, n = self.pack.runs, self.pack.n
        failed: dict[int, str] = {}
        obs = np.zeros((runs, self.obs_dim), dtype=np.float32)
        for i in rows:
            obs[i], reset_info = self.envs[i].reset(seed=self.seeds[i] if first else None)
            if "wqe_error" in reset_info:
                failed.setdefault(i, reset_info["wqe_error"])
        active = [i for i in rows if i not in failed]
        ret, choices = np.zeros(runs), np.zeros((runs, n), dtype=np.int64)
        while active:
            a, k = self.pack.act(obs)  # Eq. 9, every run at once (the rows not testing are ignored)
            a = np.clip(a, self.low, self.high).astype(np.float32)
            for i in list(active):
                choices[i, k[i]] += 1
                obs[i], r, terminated, truncated, step_info = self.envs[i].step(a[i])
                ret[i] += r
                if "wqe_error" in step_info:
                    failed.setdefault(i, step_info["wqe_error"])
                if terminated or truncated:
                    active.remove(i)
        rows = [i for i in rows if i not in failed]
        weights, tds = self.pack.weights(), self.pack.pop_mean_abs_td(rows)
        points = [(i, TestRecord(step, int(episodes[i]), float(ret[i]), weights[i].tolist(), choices[i].tolist(), td))
                  for i, td in zip(rows, tds)]
        return points, failed
