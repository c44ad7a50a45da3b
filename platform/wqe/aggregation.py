"""Scoring the ensemble's candidate actions (paper Section 3.1, Eq. 7-9).

Every actor ``j`` proposes an action ``a_j``; every critic ``i`` scores every action, giving the matrix
``q[i, j] = Q_i(s, a_j)``. A strategy turns that matrix into one score per action and the ensemble acts with
the argmax actor (Eq. 9):

- ``average``: ``mean_i q[i, j]`` (Q-averaging, the ACE baseline).
- ``softmax_average``: ``mean_i softmax_j(q[i, :])[j]``, uniform W (Eq. 7 without Eq. 8's weights).
- ``tderror``: ``sum_i w_i q[i, j]`` with ``W = softmax(W_raw)`` (Eq. 8 on raw Q).
- ``softmax_tderror``: ``sum_i w_i softmax_j(q[i, :])[j]`` (Eq. 7 + Eq. 8, the full model).

Non-finite input (a diverged critic or actor), documented behaviour:

1. An action whose column is non-finite for *every* critic (a NaN action, say) is invalid: its score is
   ``-inf`` so it is never chosen while a valid action exists.
2. Among the valid actions, a critic whose row holds any non-finite value is dropped: its weight becomes 0 and
   the remaining critics' weights are renormalised.
3. A non-finite raw weight counts as weight 0. If no critic is left with positive weight, every valid action
   scores 0 (a tie, so argmax picks the first valid actor).

The result therefore never holds NaN. All arithmetic runs in float64 with log-sum-exp softmaxes and weighted
sums whose weights add to one, so no finite input overflows.
"""

from __future__ import annotations

import numpy as np
import torch

from wqe.vocab import STRATEGIES, WEIGHTED_STRATEGIES, Strategy, check_strategy  # noqa: F401 - re-exported


def critic_weights(weights_raw: torch.Tensor | np.ndarray, valid: torch.Tensor | None = None) -> torch.Tensor:
    """W = softmax(W_raw) over the last axis (Eq. 8), restricted to ``valid`` critics; float64."""
    w_raw = torch.as_tensor(weights_raw, dtype=torch.float64)
    ok = torch.isfinite(w_raw)
    if valid is not None:
        ok = ok & valid
    logits = torch.where(ok, w_raw, torch.full_like(w_raw, -torch.inf))
    any_ok = ok.any(dim=-1, keepdim=True)
    # log-sum-exp softmax; rows without a usable critic get all-zero weights instead of NaN.
    safe = torch.where(any_ok, logits, torch.zeros_like(logits))
    w = torch.softmax(safe, dim=-1)
    return torch.where(any_ok, w, torch.zeros_like(w))


def scores(
    q: torch.Tensor | np.ndarray,
    weights_raw: torch.Tensor | np.ndarray | None,
    strategy: str,
) -> torch.Tensor:
    """Score each candidate action: ``q`` is ``[..., n_critics, n_actions]``, the result ``[..., n_actions]``.

    ``weights_raw`` (``[..., n_critics]``) is only read by the ``tderror`` strategies; ``None`` means zeros.
    The ensemble's action is the argmax of the result (Eq. 9).
    """
    check_strategy(strategy)
    fast = _scores_finite(q, weights_raw, strategy)
    return torch.from_numpy(fast) if fast is not None else _scores_safe(q, weights_raw, strategy)


def _scores_safe(q: torch.Tensor | np.ndarray, weights_raw: torch.Tensor | np.ndarray | None,
                 strategy: str) -> torch.Tensor:
    """:func:`scores` with the non-finite rules above, for any input."""
    q64 = torch.as_tensor(q, dtype=torch.float64)
    if q64.dim() < 2:
        raise ValueError(f"q must have shape [..., n_critics, n_actions], got {tuple(q64.shape)}")
    n_critics = q64.shape[-2]
    finite = torch.isfinite(q64)
    action_ok = finite.any(dim=-2)  # [..., n_actions]: some critic could score it
    # A critic takes part only if it scores every valid action with a finite value.
    critic_ok = (finite | ~action_ok.unsqueeze(-2)).all(dim=-1) & action_ok.any(dim=-1, keepdim=True)

    if strategy in WEIGHTED_STRATEGIES:
        if weights_raw is None:
            weights_raw = torch.zeros(q64.shape[:-1], dtype=torch.float64)
        w_raw = torch.as_tensor(weights_raw, dtype=torch.float64)
        if w_raw.shape[-1] != n_critics:
            raise ValueError(f"weights_raw has {w_raw.shape[-1]} critics, q has {n_critics}")
        w_raw = w_raw.expand(q64.shape[:-1])
    else:
        w_raw = torch.zeros(q64.shape[:-1], dtype=torch.float64)
    w = critic_weights(w_raw, critic_ok)  # [..., n_critics], zero for dropped critics

    # Invalid entries never enter the arithmetic: they are zeroed here and masked out below.
    usable = finite & critic_ok.unsqueeze(-1) & action_ok.unsqueeze(-2)
    if strategy in ("softmax_average", "softmax_tderror"):
        # Eq. 7: each critic as a softmax policy over the valid actions, via log-sum-exp.
        logits = torch.where(usable, q64, torch.full_like(q64, -torch.inf))
        row_ok = usable.any(dim=-1, keepdim=True)
        logits = torch.where(row_ok, logits, torch.zeros_like(logits))
        per_critic = torch.where(usable, torch.softmax(logits, dim=-1), torch.zeros_like(q64))
    else:
        per_critic = torch.where(usable, q64, torch.zeros_like(q64))

    # Eq. 8: q_w = W^T Q. A weighted sum with weights summing to one cannot overflow on finite input.
    out = (w.unsqueeze(-1) * per_critic).sum(dim=-2)
    return torch.where(action_ok, out, torch.full_like(out, -torch.inf))


def _softmax_np(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))  # log-sum-exp shift: no overflow
    return e / e.sum(axis=-1, keepdims=True)


def _scores_finite(q: torch.Tensor | np.ndarray, weights_raw: torch.Tensor | np.ndarray | None,
                   strategy: str) -> np.ndarray | None:
    """The same scores in a few numpy operations when every input is finite (the common case, and the
    one that runs at every environment step); None when anything is non-finite or the shapes are off."""
    q64 = (q.detach().cpu().numpy() if isinstance(q, torch.Tensor) else np.asarray(q)).astype(np.float64, copy=False)
    if q64.ndim < 2 or not np.isfinite(q64).all():
        return None
    if strategy in WEIGHTED_STRATEGIES:
        if weights_raw is None:
            w_raw = np.zeros(q64.shape[:-1])
        else:
            w_raw = weights_raw.detach().cpu().numpy() if isinstance(weights_raw, torch.Tensor) else np.asarray(weights_raw)
            w_raw = w_raw.astype(np.float64, copy=False)
            if w_raw.shape[-1:] != q64.shape[-2:-1] or not np.isfinite(w_raw).all():
                return None
        w = _softmax_np(np.broadcast_to(w_raw, q64.shape[:-1]))
    else:
        w = np.full(q64.shape[:-1], 1.0 / q64.shape[-2])
    per_critic = _softmax_np(q64) if strategy in ("softmax_average", "softmax_tderror") else q64
    return np.einsum("...i,...ij->...j", w, per_critic)


def choose(q: torch.Tensor | np.ndarray, weights_raw: torch.Tensor | np.ndarray | None, strategy: str) -> torch.Tensor:
    """Index of the acting actor, ``argmax`` of :func:`scores` (Eq. 9); ties go to the lowest index."""
    return torch.argmax(scores(q, weights_raw, strategy), dim=-1)


def choose_np(q: np.ndarray, weights_raw: np.ndarray | None, strategy: str) -> np.ndarray:
    """:func:`choose` returning numpy indices (the acting path: the finite case never leaves numpy)."""
    return np.argmax(scores(q, weights_raw, strategy).numpy(), axis=-1)
