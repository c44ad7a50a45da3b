"""The critic weights W of each run (paper Section 3.2, Eq. 10): W = softmax(W_raw), learned from TD errors.

``L(W_raw) = sum over the minibatch and critics of w_i delta_i^2``; its gradient is the softmax Jacobian
applied to the summed squared TD errors, and Adam takes one step per update round. W is float64 numpy: it is
tiny, and a diverged critic's huge or NaN error must still move its weight down (it counts as ``TD_SQ_CAP``).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from wqe import aggregation

#: A diverged critic's squared TD error (NaN or inf) counts as this much in Eq. 10, so its weight still falls.
TD_SQ_CAP = 1e30


class _VectorAdam:
    """Adam (TF/torch defaults: betas 0.9/0.999, eps 1e-8) for the small float64 array W_raw ``[R, n]``."""

    def __init__(self, shape: tuple[int, ...], lr: np.ndarray | float, b1: float = 0.9, b2: float = 0.999,
                 eps: float = 1e-8) -> None:
        self.lr, self.b1, self.b2, self.eps = lr, b1, b2, eps
        self.m, self.v = np.zeros(shape), np.zeros(shape)
        self.t_rows = np.zeros(shape[0], dtype=np.int64)  # each row's own step count (rows may step apart)

    def step_rows(self, x: np.ndarray, g: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Return ``x`` (the listed rows of the parameter) after one Adam step of those rows only, each with its
        own step count (runs of a pack across ensembles make different numbers of W steps)."""
        self.t_rows[rows] += 1
        m = self.b1 * self.m[rows] + (1 - self.b1) * g
        v = self.b2 * self.v[rows] + (1 - self.b2) * g * g
        self.m[rows], self.v[rows] = m, v
        c1 = np.array([1 - self.b1**int(t) for t in self.t_rows[rows]]).reshape(-1, 1)
        c2 = np.array([1 - self.b2**int(t) for t in self.t_rows[rows]]).reshape(-1, 1)
        lr = self.lr[rows] if np.ndim(self.lr) else self.lr
        return x - lr * (m / c1) / (np.sqrt(v / c2) + self.eps)

    def keep(self, rows: Sequence[int]) -> None:
        """Keep only these rows' moments, step counts and learning rates (runs that left the pack)."""
        self.m, self.v, self.t_rows = self.m[rows], self.v[rows], self.t_rows[rows]
        if np.ndim(self.lr):
            self.lr = self.lr[rows]


class CriticWeights:
    """W_raw ``[R, n]`` of R runs, each with its own strategy and W learning rate; plus the |TD| record."""

    def __init__(self, strategies: Sequence[str], n: int, weight_lrs: Sequence[float]) -> None:
        runs = len(strategies)
        self.runs, self.n = runs, n
        # Eqs. 8 and 10: W = softmax(W_raw), W_raw from zeros; learned only by the tderror strategies.
        self.learn = np.array([s in aggregation.WEIGHTED_STRATEGIES and n > 1 for s in strategies])
        self.any_learn = bool(self.learn.any())
        self.w_raw = np.zeros((runs, n))
        self.adam = _VectorAdam((runs, n), np.asarray(weight_lrs, dtype=np.float64).reshape(-1, 1))
        self.td_abs_sum = np.zeros((runs, n))
        self.td_count = np.zeros(runs, dtype=np.int64)

    def keep(self, rows: Sequence[int]) -> None:
        """Keep only the runs ``rows`` (in this order): the others left the pack (pruned or failed)."""
        rows = list(rows)
        self.runs = len(rows)
        self.learn = self.learn[rows]
        self.any_learn = bool(self.learn.any())  # W steps of runs that do not learn W change none of their numbers
        self.w_raw, self.td_abs_sum, self.td_count = self.w_raw[rows], self.td_abs_sum[rows], self.td_count[rows]
        self.adam.keep(rows)

    def weights(self) -> np.ndarray:
        """Every run's current critic weights W ``[R, n]`` (uniform for the average strategies)."""
        w = np.full((self.runs, self.n), 1.0 / self.n)
        for r in np.flatnonzero(self.learn):
            w[r] = aggregation.critic_weights(self.w_raw[r]).numpy()
        return w

    def step(self, td: torch.Tensor, rows: np.ndarray | None = None) -> None:
        """One Adam step of Eq. 10 on the TD errors ``[R, n, B]`` (no gradient reaches the critics); with
        ``rows``, of those runs only (a pack across ensembles, whose runs make different numbers of rounds)."""
        rows = np.arange(self.runs) if rows is None else rows
        d = td.detach().double().cpu().square().sum(dim=-1).numpy()[rows]
        d = np.minimum(np.nan_to_num(d, nan=TD_SQ_CAP, posinf=TD_SQ_CAP), TD_SQ_CAP)
        w_raw = self.w_raw[rows]
        w = aggregation.critic_weights(w_raw).numpy()
        # dL/dW_raw_j = w_j (D_j - sum_i w_i D_i), the softmax Jacobian applied to D.
        stepped = self.adam.step_rows(w_raw, w * (d - (w * d).sum(axis=-1, keepdims=True)), rows)
        self.w_raw[rows] = np.where(self.learn[rows, None], stepped, w_raw)

    def record(self, td: torch.Tensor, rows: np.ndarray | None = None) -> None:
        """Add one round's mean |TD error| per critic ``[R, n, B]`` to the record shown at test points (with
        ``rows``: of those runs only)."""
        rows = np.arange(self.runs) if rows is None else rows
        self.td_abs_sum[rows] += td.abs().mean(dim=-1).double().cpu().numpy()[rows]
        self.td_count[rows] += 1

    def pop_mean_abs_td(self, rows: Sequence[int] | None = None) -> list[list[float]]:
        """Each run's mean |TD error| per critic since its last pop (NaN before any update), then reset.

        ``rows``: only these runs (in this order); runs of a pack test at their own times when episodes vary."""
        rows = list(range(self.runs)) if rows is None else list(rows)
        out = []
        for r in rows:
            count = self.td_count[r]
            out.append([float("nan")] * self.n if count == 0 else (self.td_abs_sum[r] / count).tolist())
            self.td_abs_sum[r] = 0.0
            self.td_count[r] = 0
        return out

    def row_state(self, r: int) -> dict[str, Any]:
        """Run r's W_raw, its Adam state and its |TD| record since the last test, for a checkpoint."""
        return {"w_raw": self.w_raw[r].copy(), "m": self.adam.m[r].copy(), "v": self.adam.v[r].copy(),
                "t": int(self.adam.t_rows[r]), "td_abs_sum": self.td_abs_sum[r].copy(),
                "td_count": int(self.td_count[r])}

    def load_row_state(self, r: int, state: dict[str, Any]) -> None:
        """Put run r's saved W state back."""
        if np.shape(state["w_raw"]) != (self.n,):
            raise ValueError(f"checkpoint has W for {np.shape(state['w_raw'])} critics, this run has {self.n}")
        self.w_raw[r], self.adam.m[r], self.adam.v[r] = state["w_raw"], state["m"], state["v"]
        self.adam.t_rows[r] = state["t"]
        self.td_abs_sum[r], self.td_count[r] = state["td_abs_sum"], state["td_count"]
