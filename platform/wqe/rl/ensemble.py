"""The Online Weighted Q-Ensemble (paper Section 3): n DDPG members, one shared replay buffer, learned W.

Members that share an architecture and an update schedule (hidden sizes, activation, minibatch, replay steps)
form a :class:`MemberGroup`: one stacked tensor program with per-member hyperparameters as tensors.

Update schedule, per environment step (``authors-code.md`` 3.4-3.5, with the authors' bugs fixed):
- member i makes ``replay_steps_i / minibatch_i`` gradient updates per step; a fractional rate such as
  64/128 = 0.5 is kept with a credit counter (one update every second step), so the long-run rate is exact;
- every update *round* draws one minibatch of the largest member batch size; a member with batch b uses its
  first b rows (itself a uniform sample), so all members see the same transitions, as in the authors' code;
- a soft target update ``theta' <- theta' + tau (theta - theta')`` (Eq. 2) follows every ``interval``-th
  gradient update of that member (the interval counts gradient updates, GRL's unit, not episode steps);
- after the critic and actor updates of a round, one Adam step on ``W_raw`` (Eq. 6) with the TD errors that
  every critic computed on the round's common first ``min(minibatch)`` rows, using the replayed action.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from wqe import aggregation
from wqe.rl.config import MemberConfig
from wqe.rl.networks import (BatchedAdam, Params, activation, actor_forward, critic_forward, init_actor,
                             init_critic)
from wqe.rl.replay import Batch, ReplayBuffer

#: A diverged critic's squared TD error (NaN or inf) counts as this much in Eq. 6, so its weight still falls.
TD_SQ_CAP = 1e30


def _col(values: list[float], device: torch.device) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32, device=device).reshape(-1, 1)


class _VectorAdam:
    """Adam (TF/torch defaults: betas 0.9/0.999, eps 1e-8) for the small float64 vector W_raw."""

    def __init__(self, n: int, lr: float, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8) -> None:
        self.lr, self.b1, self.b2, self.eps = lr, b1, b2, eps
        self.m, self.v, self.t = np.zeros(n), np.zeros(n), 0

    def step(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Return x after one Adam step along gradient g."""
        self.t += 1
        self.m = self.b1 * self.m + (1 - self.b1) * g
        self.v = self.b2 * self.v + (1 - self.b2) * g * g
        m_hat = self.m / (1 - self.b1**self.t)
        v_hat = self.v / (1 - self.b2**self.t)
        return x - self.lr * m_hat / (np.sqrt(v_hat) + self.eps)


class MemberGroup:
    """E members of one architecture and schedule, stacked: parameters ``[E, ...]``, hyperparameters ``[E, 1]``."""

    def __init__(self, members: list[MemberConfig], indices: list[int], obs_dim: int, act_dim: int,
                 action_high: torch.Tensor, gen: torch.Generator, device: torch.device) -> None:
        self.members, self.indices = members, indices
        e = len(members)
        h1, h2, act = members[0].architecture
        self.batch, self.replay_steps = members[0].minibatch, members[0].replay_steps
        self.act = activation(act)
        self.action_high = action_high
        self.actor = [p.to(device).requires_grad_() for p in init_actor(e, obs_dim, act_dim, h1, h2, gen)]
        self.critic = [p.to(device).requires_grad_() for p in init_critic(e, obs_dim, act_dim, h1, h2, gen)]
        # Target networks start as exact copies (the authors' code initialised them independently: bug 7.5).
        self.actor_target = [p.detach().clone() for p in self.actor]
        self.critic_target = [p.detach().clone() for p in self.critic]
        self.gamma = _col([m.discount for m in members], device)
        self.reward_scale = _col([m.reward_scale for m in members], device)
        self.tau = torch.tensor([m.tau for m in members], dtype=torch.float32, device=device)
        self.intervals = [m.interval for m in members]
        self.opt_actor = BatchedAdam(self.actor, torch.tensor([m.lr_actor for m in members], device=device))
        self.opt_critic = BatchedAdam(self.critic, torch.tensor([m.lr_critic for m in members], device=device))
        self.n_updates = 0
        self.credit = 0

    def propose(self, s: torch.Tensor) -> torch.Tensor:
        """Every member's action for states ``s [B, obs]``: ``[E, B, act]``."""
        return actor_forward(self.actor, s, self.act, self.action_high)

    def q(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Every member's critic on shared ``s [N, obs]`` and ``a [N, act]``: ``[E, N]``."""
        return critic_forward(self.critic, s, a, self.act)

    def _target(self, b: Batch) -> torch.Tensor:
        # Eq. 1: y = r * rs_i + gamma_i * Q'_i(s', mu'_i(s')), no bootstrap past a true termination.
        a2 = actor_forward(self.actor_target, b.next_obs, self.act, self.action_high)
        q2 = critic_forward(self.critic_target, b.next_obs, a2, self.act)
        return b.rew * self.reward_scale + self.gamma * b.not_done * q2

    @torch.no_grad()
    def td(self, b: Batch) -> torch.Tensor:
        """TD errors ``y - Q(s, a)`` on the replayed actions, without updating: ``[E, B]``."""
        return self._target(b) - critic_forward(self.critic, b.obs, b.act, self.act)

    def update(self, b: Batch) -> torch.Tensor:
        """One DDPG gradient update of every member on ``b``; returns the pre-update TD errors ``[E, B]``."""
        with torch.no_grad():
            y = self._target(b)
        q = critic_forward(self.critic, b.obs, b.act, self.act)
        # Sum over members of each member's batch-mean squared error: gradients stay per member.
        critic_loss = (q - y).square().mean(dim=1).sum()
        self.opt_critic.step(list(torch.autograd.grad(critic_loss, self.critic)))
        td = (y - q).detach()

        # Actor step (Eq. 2 of DDPG): ascend Q_i(s, mu_i(s)) through the freshly updated, frozen critic.
        frozen = [p.detach() for p in self.critic]
        actor_loss = -critic_forward(frozen, b.obs, self.propose(b.obs), self.act).mean(dim=1).sum()
        self.opt_actor.step(list(torch.autograd.grad(actor_loss, self.actor)))

        self.n_updates += 1
        due = [self.n_updates % i == 0 for i in self.intervals]
        if any(due):
            rate = (self.tau * torch.tensor(due, dtype=torch.float32, device=self.tau.device)).reshape(-1, 1, 1)
            with torch.no_grad():
                for t, p in zip(self.actor_target + self.critic_target, self.actor + self.critic):
                    t.add_((p - t) * rate)
        return td

    def parameters(self) -> dict[str, Params]:
        """The four stacked networks by name."""
        return {"actor": self.actor, "critic": self.critic,
                "actor_target": self.actor_target, "critic_target": self.critic_target}


class Ensemble:
    """n members acting through a scored vote of their critics (Eq. 3-5) and learning W online (Eq. 6)."""

    def __init__(self, members: list[MemberConfig], obs_dim: int, act_dim: int, action_high: np.ndarray,
                 strategy: str = "softmax_tderror", weight_lr: float = 1e-4,
                 td_units: Literal["scaled", "env"] = "scaled", seed: int = 0,
                 device: torch.device | str = "cpu") -> None:
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self.members = list(members)
        self.n = len(members)
        self.strategy = aggregation.check_strategy(strategy)
        self.td_units = td_units
        self.device = torch.device(device)
        self.act_dim = act_dim
        self.action_high = torch.as_tensor(np.asarray(action_high), dtype=torch.float32, device=self.device)
        gen = torch.Generator().manual_seed(seed)
        keyed: dict[tuple, list[int]] = {}
        for i, m in enumerate(members):
            keyed.setdefault((*m.architecture, m.minibatch, m.replay_steps), []).append(i)
        self.groups = [MemberGroup([members[i] for i in idx], idx, obs_dim, act_dim, self.action_high, gen,
                                   self.device) for idx in keyed.values()]
        order = [i for g in self.groups for i in g.indices]
        self.inverse = torch.as_tensor(np.argsort(order), device=self.device)  # grouped rows -> member order
        self.batch_max = max(m.minibatch for m in members)
        self.batch_min = min(m.minibatch for m in members)
        self.reward_scale = torch.tensor([m.reward_scale for m in members], dtype=torch.float32,
                                         device=self.device).reshape(-1, 1)
        # Eq. 4/6: W = softmax(W_raw), W_raw from zeros; learned only by the tderror strategies.
        self.learn_weights = self.strategy in aggregation.WEIGHTED_STRATEGIES and self.n > 1
        self.w_raw = np.zeros(self.n)
        self.w_adam = _VectorAdam(self.n, weight_lr)
        self.td_abs_sum = np.zeros(self.n)
        self.td_count = 0

    # ----------------------------------------------------------------------------------------------- acting
    def weights(self) -> np.ndarray:
        """The current critic weights W (uniform for the average strategies)."""
        if not self.learn_weights:
            return np.full(self.n, 1.0 / self.n)
        return aggregation.critic_weights(self.w_raw).numpy()

    @torch.no_grad()
    def propose(self, obs: torch.Tensor) -> torch.Tensor:
        """Every actor's action at one state ``obs [obs_dim]``: ``[n, act]`` in member order."""
        s = obs.reshape(1, -1)
        acts = torch.cat([g.propose(s)[:, 0] for g in self.groups])
        return acts[self.inverse]

    @torch.no_grad()
    def q_matrix(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``q[i, j] = Q_i(s, a_j)``: every critic scores every proposed action, ``[n, n]``."""
        s = obs.reshape(1, -1).expand(actions.shape[0], -1)
        rows = torch.cat([g.q(s, actions) for g in self.groups])
        return rows[self.inverse]

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        """The greedy ensemble action (Eq. 5) and the index of the actor that proposed it."""
        s = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        actions = self.propose(s)
        if self.n == 1:
            chosen = 0
        else:
            q = self.q_matrix(s, actions).cpu()
            chosen = int(aggregation.choose(q, self.w_raw, self.strategy))
        return self._safe(actions[chosen]), chosen

    @torch.no_grad()
    def member_action(self, obs: np.ndarray, k: int) -> np.ndarray:
        """Member k's own greedy action (alternate training mode)."""
        s = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        return self._safe(self.propose(s)[k])

    @staticmethod
    def _safe(a: torch.Tensor) -> np.ndarray:
        # A diverged actor can output NaN; no NaN may reach the environment or the buffer.
        out = a.cpu().numpy().astype(np.float64)
        return out if np.isfinite(out).all() else np.zeros_like(out)

    # --------------------------------------------------------------------------------------------- learning
    def train_step(self, buffer: ReplayBuffer, gen: torch.Generator) -> int:
        """All gradient updates due after one environment step; returns the number of update rounds."""
        due = []
        for g in self.groups:
            g.credit += g.replay_steps
            k = g.credit // g.batch
            g.credit -= k * g.batch
            due.append(k)
        rounds = max(due)
        for r in range(rounds):
            batch = buffer.sample(self.batch_max, gen)
            common = batch.head(self.batch_min)
            tds = [g.update(batch.head(g.batch))[:, :self.batch_min] if r < k else g.td(common)
                   for g, k in zip(self.groups, due)]
            td = torch.cat(tds)[self.inverse]
            if self.td_units == "env":
                td = td / self.reward_scale  # the authors' later correction: TD errors in env reward units
            self._record_td(td)
            if self.learn_weights:
                self._weight_step(td)
        return rounds

    def _record_td(self, td: torch.Tensor) -> None:
        self.td_abs_sum += td.abs().mean(dim=1).double().cpu().numpy()
        self.td_count += 1

    def _weight_step(self, td: torch.Tensor) -> None:
        # Eq. 6: L(W_raw) = sum_b sum_i w_i delta_i^2 with w = softmax(W_raw); no gradient reaches the critics.
        d = td.detach().double().cpu().square().sum(dim=1).numpy()
        d = np.minimum(np.nan_to_num(d, nan=TD_SQ_CAP, posinf=TD_SQ_CAP), TD_SQ_CAP)
        w = aggregation.critic_weights(self.w_raw).numpy()
        # dL/dW_raw_j = w_j (D_j - sum_i w_i D_i), the softmax Jacobian applied to D.
        self.w_raw = self.w_adam.step(self.w_raw, w * (d - np.dot(w, d)))

    def pop_mean_abs_td(self) -> list[float]:
        """Mean |TD error| per critic since the last call (NaN before any update), then reset."""
        if self.td_count == 0:
            out = [float("nan")] * self.n
        else:
            out = (self.td_abs_sum / self.td_count).tolist()
        self.td_abs_sum[:] = 0.0
        self.td_count = 0
        return out
