"""The Online Weighted Q-Ensemble (paper Section 3): n DDPG members, one shared replay buffer, learned W.

:class:`EnsemblePack` holds the ensembles of R independent runs that train in lockstep in one process; every
run has its own members, replay buffer rows, W and aggregation strategy. :class:`Ensemble` is one run's face
of a pack of one.

Members that share an architecture and an update schedule (hidden sizes, activation, minibatch, replay steps)
form a :class:`MemberGroup`, across all R runs: one stacked tensor program of ``E = R * e`` members (run-major)
with per-member hyperparameters as tensors. With ``layout="pad"``, ReLU members of one schedule but different
widths share a group too, zero-padded to the widest (exact: a padded unit's pre-activation is 0, ReLU passes
no gradient at 0, so padded weights get zero gradients and stay zero under Adam and the soft update).

Update schedule, per environment step (docs/authors-code.md, "DDPG members", with the authors' bugs fixed):
- member i makes ``replay_steps_i / minibatch_i`` gradient updates per step; a fractional rate such as
  64/128 = 0.5 is kept with a credit counter (one update every second step), so the long-run rate is exact;
- every update *round* draws one minibatch of the largest member batch size per run; a member with batch b
  uses its first b rows (itself a uniform sample), so a run's members see the same transitions, as in the
  authors' code;
- a soft target update ``theta' <- theta' + tau (theta - theta')`` (Eqs. 4-5) follows every ``interval``-th
  gradient update of that member (the interval counts gradient updates, GRL's unit, not episode steps);
- after the critic and actor updates of a round, one Adam step on each run's ``W_raw`` (Eq. 10) with the TD
  errors that every critic computed on the round's common first ``min(minibatch)`` rows, using the replayed
  action.
"""

from __future__ import annotations

from typing import Any, Literal, Sequence

import numpy as np
import torch

from wqe import aggregation
from wqe.rl.config import MemberConfig
from wqe.rl.networks import (BatchedAdam, Params, activation, actor_forward, critic_forward, critic_of_actions,
                             critic_scores, init_actor, init_critic, per_member, split_w2)
from wqe.rl.replay import Batch, ReplayBuffer

#: A diverged critic's squared TD error (NaN or inf) counts as this much in Eq. 10, so its weight still falls.
TD_SQ_CAP = 1e30
Layout = Literal["group", "pad"]


def _col(values: list[float], device: torch.device) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32, device=device).reshape(-1, 1)


def shape_key(m: MemberConfig) -> tuple:
    """What must agree for members to share one stacked program: architecture and update schedule."""
    return (*m.architecture, m.minibatch, m.replay_steps)


class _VectorAdam:
    """Adam (TF/torch defaults: betas 0.9/0.999, eps 1e-8) for the small float64 array W_raw ``[R, n]``."""

    def __init__(self, shape: tuple[int, ...], lr: np.ndarray | float, b1: float = 0.9, b2: float = 0.999,
                 eps: float = 1e-8) -> None:
        self.lr, self.b1, self.b2, self.eps = lr, b1, b2, eps
        self.m, self.v, self.t = np.zeros(shape), np.zeros(shape), 0

    def step(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Return x after one Adam step along gradient g."""
        self.t += 1
        self.m = self.b1 * self.m + (1 - self.b1) * g
        self.v = self.b2 * self.v + (1 - self.b2) * g * g
        m_hat = self.m / (1 - self.b1**self.t)
        v_hat = self.v / (1 - self.b2**self.t)
        return x - self.lr * m_hat / (np.sqrt(v_hat) + self.eps)


def _pad_layer(w: torch.Tensor, b: torch.Tensor, rows: list[tuple[int, int, int]], in_width: int, fan_out: int,
               out_width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero-pad a stacked layer: ``rows`` maps (source start, length, target start) of the input rows."""
    e = w.shape[0]
    wp = torch.zeros(e, in_width, out_width)
    for src, n, dst in rows:
        wp[:, dst:dst + n, :fan_out] = w[:, src:src + n]
    bp = torch.zeros(e, 1, out_width)
    bp[:, :, :fan_out] = b
    return wp, bp


def _pad_actor(p: Params, h1: int, h2: int, obs: int, act: int, w1: int, w2: int) -> Params:
    return [*_pad_layer(p[0], p[1], [(0, obs, 0)], obs, h1, w1), *_pad_layer(p[2], p[3], [(0, h1, 0)], w1, h2, w2),
            *_pad_layer(p[4], p[5], [(0, h2, 0)], w2, act, act)]


def _pad_critic(p: Params, h1: int, h2: int, obs: int, act: int, w1: int, w2: int) -> Params:
    # The second layer's input is [h1 units, action]: the action rows move behind the padded units.
    return [*_pad_layer(p[0], p[1], [(0, obs, 0)], obs, h1, w1),
            *_pad_layer(p[2], p[3], [(0, h1, 0), (h1, act, w1)], w1 + act, h2, w2),
            *_pad_layer(p[4], p[5], [(0, h2, 0)], w2, 1, 1)]


class MemberGroup:
    """E = R * e members of one program, stacked run-major: parameters ``[E, ...]``, hyperparameters ``[E, 1]``.

    ``indices`` are the e members' positions within a run. Inputs marked per run (``[R, B, ...]``) are shared
    by each run's e members; see :func:`wqe.rl.networks.dense`.
    """

    def __init__(self, members: list[MemberConfig], indices: list[int], runs: int, actor: Params, critic: Params,
                 action_high: torch.Tensor, device: torch.device) -> None:
        self.members, self.indices, self.runs = members, indices, runs
        self.e = len(indices)
        self.batch, self.replay_steps = members[0].minibatch, members[0].replay_steps
        self.act = activation(members[0].activation)
        self.action_high = action_high
        self.actor = [p.to(device).requires_grad_() for p in actor]
        self.critic = [p.to(device).requires_grad_() for p in critic]
        # Target networks start as exact copies (the authors' code initialised them independently: docs/authors-code.md B5).
        self.actor_target = [p.detach().clone() for p in self.actor]
        self.critic_target = [p.detach().clone() for p in self.critic]
        # Views of the critic without autograd (Adam updates the parameters in place, so they stay current).
        self.critic_frozen = [p.detach() for p in self.critic]
        self.w2_frozen = split_w2(self.critic_frozen, self.critic[0].shape[-1])
        self.gamma = _col([m.discount for m in members], device)
        self.reward_scale = _col([m.reward_scale for m in members], device)
        self.tau = torch.tensor([m.tau for m in members], dtype=torch.float32, device=device)
        self.intervals = np.array([m.interval for m in members])
        self.opt_actor = BatchedAdam(self.actor, torch.tensor([m.lr_actor for m in members], device=device))
        self.opt_critic = BatchedAdam(self.critic, torch.tensor([m.lr_critic for m in members], device=device))
        self.n_updates = 0
        self.credit = 0

    def _pm(self, x: torch.Tensor) -> torch.Tensor:
        # A per-run [R, B] tensor as [E, B] for elementwise use (a run of one broadcasts as it is).
        return x[0] if self.runs == 1 else per_member(x, self.e)

    def propose(self, s: torch.Tensor) -> torch.Tensor:
        """Every member's action for its run's states ``s [R, B, obs]``: ``[E, B, act]``."""
        return actor_forward(self.actor, s, self.act, self.action_high, shared=True)

    def q(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Every member's critic on its run's ``s [R, N, obs]`` and ``a [R, N, act]``: ``[E, N]``."""
        return critic_forward(self.critic, s, a, self.act, shared_s=True, shared_a=True)

    def q_actions(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Every member's critic at its run's one state ``s [R, 1, obs]`` for N actions ``a [R, N, act]``: ``[E, N]``."""
        return critic_scores(self.critic_frozen, s, a, self.act, self.w2_frozen)

    def _target(self, b: Batch) -> torch.Tensor:
        # Eq. 3: y = r * rs_i + gamma_i * Q'_i(s', mu'_i(s')), no bootstrap past a true termination.
        a2 = actor_forward(self.actor_target, b.next_obs, self.act, self.action_high, shared=True)
        q2 = critic_forward(self.critic_target, b.next_obs, a2, self.act, shared_s=True)
        return self._pm(b.rew) * self.reward_scale + self.gamma * self._pm(b.not_done) * q2

    @torch.no_grad()
    def td(self, b: Batch) -> torch.Tensor:
        """TD errors ``y - Q(s, a)`` on the replayed actions, without updating: ``[E, B]``."""
        return self._target(b) - self.q(b.obs, b.act)

    def update(self, b: Batch) -> torch.Tensor:
        """One DDPG gradient update of every member on its run's ``b``; returns the pre-update TD errors ``[E, B]``."""
        with torch.no_grad():
            y = self._target(b)
        q = self.q(b.obs, b.act)
        # Sum over members of each member's batch-mean squared error: gradients stay per member.
        critic_loss = (q - y).square().mean(dim=1).sum()
        self.opt_critic.step(list(torch.autograd.grad(critic_loss, self.critic)))
        td = (y - q).detach()

        # Actor step (Eq. 6): ascend Q_i(s, mu_i(s)) through the freshly updated, frozen critic.
        actor_loss = -critic_of_actions(self.critic_frozen, b.obs, self.propose(b.obs), self.act,
                                        self.w2_frozen).mean(dim=1).sum()
        self.opt_actor.step(list(torch.autograd.grad(actor_loss, self.actor)))

        self.n_updates += 1
        due = self.n_updates % self.intervals == 0
        if due.any():
            rate = (self.tau * torch.from_numpy(due.astype(np.float32)).to(self.tau.device)).reshape(-1, 1, 1)
            with torch.no_grad():
                targets, online = self.actor_target + self.critic_target, self.actor + self.critic
                diffs = torch._foreach_sub(online, targets)
                torch._foreach_mul_(diffs, [rate] * len(diffs))
                torch._foreach_add_(targets, diffs)
        return td

    def parameters(self) -> dict[str, Params]:
        """The four stacked networks by name."""
        return {"actor": self.actor, "critic": self.critic,
                "actor_target": self.actor_target, "critic_target": self.critic_target}


class EnsemblePack:
    """The ensembles of R runs in lockstep: each acts by a scored vote of its critics (Eq. 7-9), learns W (Eq. 10).

    Every run has the same member shapes position by position (its hyperparameters may differ), its own
    initialisation seed, aggregation strategy, W learning rate and TD units. A run's numbers depend only on
    its own seeds: the stacked programs compute every member separately.
    """

    def __init__(self, members: Sequence[Sequence[MemberConfig]], obs_dim: int, act_dim: int,
                 action_high: np.ndarray, strategies: Sequence[str], weight_lrs: Sequence[float],
                 td_units: Sequence[str], seeds: Sequence[int], device: torch.device | str = "cpu",
                 layout: Layout = "group") -> None:
        runs = len(members)
        if runs == 0 or not members[0]:
            raise ValueError("an ensemble needs at least one member")
        shapes = [shape_key(m) for m in members[0]]
        for r, ms in enumerate(members):
            if [shape_key(m) for m in ms] != shapes:
                raise ValueError(f"run {r} of the pack has other member shapes than run 0: runs packed together "
                                 "need the same architectures and schedules, position by position")
        if not len(strategies) == len(weight_lrs) == len(td_units) == len(seeds) == runs:
            raise ValueError("one strategy, weight_lr, td_units and seed per run")
        if layout not in ("group", "pad"):
            raise ValueError(f"unknown layout {layout!r}: choose group or pad")
        if not all(u in ("scaled", "env") for u in td_units):
            raise ValueError(f"td_units must be scaled or env, got {list(td_units)}")
        self.runs, self.members, self.n = runs, [list(ms) for ms in members], len(shapes)
        self.strategies = [aggregation.check_strategy(s) for s in strategies]
        self.device = torch.device(device)
        self.action_high = torch.as_tensor(np.asarray(action_high), dtype=torch.float32, device=self.device)

        exact: dict[tuple, list[int]] = {}
        for i, key in enumerate(shapes):
            exact.setdefault(key, []).append(i)
        subgroups = list(exact.values())  # initialisation order, the same for every layout
        params = []  # params[r][k] = (actor, critic) of run r, exact-shape subgroup k
        for seed in seeds:
            gen = torch.Generator().manual_seed(int(seed))
            per_run = []
            for idx in subgroups:
                h1, h2, _ = members[0][idx[0]].architecture
                per_run.append((init_actor(len(idx), obs_dim, act_dim, h1, h2, gen),
                                init_critic(len(idx), obs_dim, act_dim, h1, h2, gen)))
            params.append(per_run)

        merged: dict[tuple, list[int]] = {}  # program key -> subgroup numbers
        for k, idx in enumerate(subgroups):
            h1, h2, act, mb, rs = shapes[idx[0]]
            key = ("relu", mb, rs) if layout == "pad" and act == "relu" else shapes[idx[0]]
            merged.setdefault(key, []).append(k)
        self.groups: list[MemberGroup] = []
        for ks in merged.values():
            indices = [i for k in ks for i in subgroups[k]]
            w1 = max(shapes[subgroups[k][0]][0] for k in ks)
            w2 = max(shapes[subgroups[k][0]][1] for k in ks)
            actor, critic = [], []
            for r in range(runs):
                for k in ks:
                    h1, h2 = shapes[subgroups[k][0]][:2]
                    a, c = params[r][k]
                    if len(ks) > 1:
                        a = _pad_actor(a, h1, h2, obs_dim, act_dim, w1, w2)
                        c = _pad_critic(c, h1, h2, obs_dim, act_dim, w1, w2)
                    actor.append(a)
                    critic.append(c)
            stack = lambda ps: [torch.cat(layer) for layer in zip(*ps)]  # noqa: E731
            configs = [members[r][i] for r in range(runs) for i in indices]
            self.groups.append(MemberGroup(configs, indices, runs, stack(actor), stack(critic), self.action_high,
                                           self.device))
        order = [i for g in self.groups for i in g.indices]
        self.inverse = torch.as_tensor(np.argsort(order), device=self.device)  # grouped rows -> member order
        self.batch_max = max(m.minibatch for m in members[0])
        self.batch_min = min(m.minibatch for m in members[0])
        self.reward_scale = torch.tensor([[m.reward_scale for m in ms] for ms in members], dtype=torch.float32,
                                         device=self.device).unsqueeze(-1)  # [R, n, 1]
        self.env_units = torch.tensor([u == "env" for u in td_units], device=self.device)
        self.any_env_units = "env" in td_units
        # Eq. 8/10: W = softmax(W_raw), W_raw from zeros; learned only by the tderror strategies.
        self.learn = np.array([s in aggregation.WEIGHTED_STRATEGIES and self.n > 1 for s in self.strategies])
        self.any_learn = bool(self.learn.any())
        self.w_raw = np.zeros((runs, self.n))
        self.w_adam = _VectorAdam((runs, self.n), np.asarray(weight_lrs, dtype=np.float64).reshape(-1, 1))
        self.td_abs_sum = np.zeros((runs, self.n))
        self.td_count = 0
        self._by_strategy = {s: np.array([r for r in range(runs) if self.strategies[r] == s])
                             for s in dict.fromkeys(self.strategies)}

    # ----------------------------------------------------------------------------------------------- acting
    def weights(self) -> np.ndarray:
        """Every run's current critic weights W ``[R, n]`` (uniform for the average strategies)."""
        w = np.full((self.runs, self.n), 1.0 / self.n)
        for r in np.flatnonzero(self.learn):
            w[r] = aggregation.critic_weights(self.w_raw[r]).numpy()
        return w

    def _rows(self, parts: list[torch.Tensor]) -> torch.Tensor:
        # Group outputs [E_g, ...] -> [R, n, ...] in member order.
        runs = self.runs
        return torch.cat([p.reshape(runs, g.e, *p.shape[1:]) for p, g in zip(parts, self.groups)], dim=1)[:, self.inverse]

    @torch.no_grad()
    def propose(self, obs: torch.Tensor) -> torch.Tensor:
        """Every actor's action at each run's state ``obs [R, obs_dim]``: ``[R, n, act]`` in member order."""
        s = obs.reshape(self.runs, 1, -1)
        return self._rows([g.propose(s)[:, 0] for g in self.groups])

    @torch.no_grad()
    def q_matrix(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``q[r, i, j] = Q_i(s_r, a_j)``: every critic of run r scores every action it proposed, ``[R, n, n]``."""
        s = obs.reshape(self.runs, 1, -1)
        return self._rows([g.q_actions(s, actions) for g in self.groups])

    def choose(self, q: torch.Tensor) -> np.ndarray:
        """Each run's acting actor for its Q matrix ``[R, n, n]`` under its own strategy (Eq. 9)."""
        qn = q.numpy()
        if len(self._by_strategy) == 1:  # the common case: skip the per-strategy gather
            return aggregation.choose_np(qn, self.w_raw, self.strategies[0])
        chosen = np.zeros(self.runs, dtype=np.int64)
        for strategy, rows in self._by_strategy.items():
            chosen[rows] = aggregation.choose_np(qn[rows], self.w_raw[rows], strategy)
        return chosen

    @torch.no_grad()
    def act(self, obs: np.ndarray, override: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Each run's greedy ensemble action ``[R, act]`` (Eq. 9) and the index of the actor that proposed it.

        ``override[r] >= 0`` makes run r act with that member's action instead (the online-mode epsilon)."""
        s = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        actions = self.propose(s)
        if self.n == 1:
            chosen = np.zeros(self.runs, dtype=np.int64)
        else:
            chosen = self.choose(self.q_matrix(s, actions).cpu())
        if override is not None:
            chosen = np.where(override >= 0, override, chosen)
        return self._safe(actions.cpu().numpy()[np.arange(self.runs), chosen]), chosen

    @torch.no_grad()
    def member_actions(self, obs: np.ndarray, k: Sequence[int]) -> np.ndarray:
        """Member ``k[r]``'s own greedy action in each run r (alternate training mode): ``[R, act]``."""
        s = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        return self._safe(self.propose(s).cpu().numpy()[np.arange(self.runs), np.asarray(k)])

    @staticmethod
    def _safe(a: np.ndarray) -> np.ndarray:
        # A diverged actor can output NaN; no NaN may reach the environment or the buffer.
        out = a.astype(np.float64)
        out[~np.isfinite(out).all(axis=-1)] = 0.0
        return out

    # --------------------------------------------------------------------------------------------- learning
    def train_step(self, buffer: ReplayBuffer, gens: torch.Generator | Sequence[torch.Generator]) -> int:
        """All gradient updates due after one environment step; returns the number of update rounds."""
        due = []
        for g in self.groups:
            g.credit += g.replay_steps
            k = g.credit // g.batch
            g.credit -= k * g.batch
            due.append(k)
        rounds = max(due)
        for r in range(rounds):
            batch = buffer.sample(self.batch_max, gens)
            common = batch.head(self.batch_min)
            tds = [g.update(batch.head(g.batch))[:, :self.batch_min] if r < k else g.td(common)
                   for g, k in zip(self.groups, due)]
            td = self._rows(tds)  # [R, n, batch_min]
            if self.any_env_units:
                # The authors' later correction: TD errors in env reward units.
                td = torch.where(self.env_units.reshape(-1, 1, 1), td / self.reward_scale, td)
            self._record_td(td)
            if self.any_learn:
                self._weight_step(td)
        return rounds

    def _record_td(self, td: torch.Tensor) -> None:
        self.td_abs_sum += td.abs().mean(dim=-1).double().cpu().numpy()
        self.td_count += 1

    def _weight_step(self, td: torch.Tensor) -> None:
        # Eq. 10: L(W_raw) = sum_b sum_i w_i delta_i^2 with w = softmax(W_raw); no gradient reaches the critics.
        d = td.detach().double().cpu().square().sum(dim=-1).numpy()
        d = np.minimum(np.nan_to_num(d, nan=TD_SQ_CAP, posinf=TD_SQ_CAP), TD_SQ_CAP)
        w = aggregation.critic_weights(self.w_raw).numpy()
        # dL/dW_raw_j = w_j (D_j - sum_i w_i D_i), the softmax Jacobian applied to D.
        stepped = self.w_adam.step(self.w_raw, w * (d - (w * d).sum(axis=-1, keepdims=True)))
        self.w_raw = np.where(self.learn[:, None], stepped, self.w_raw)

    def pop_mean_abs_td(self) -> list[list[float]]:
        """Each run's mean |TD error| per critic since the last call (NaN before any update), then reset."""
        if self.td_count == 0:
            out = [[float("nan")] * self.n for _ in range(self.runs)]
        else:
            out = (self.td_abs_sum / self.td_count).tolist()
        self.td_abs_sum[:] = 0.0
        self.td_count = 0
        return out


class Ensemble:
    """One run's ensemble: a pack of one, with single-run shapes (no leading run axis)."""

    def __init__(self, members: list[MemberConfig], obs_dim: int, act_dim: int, action_high: np.ndarray,
                 strategy: str = "softmax_tderror", weight_lr: float = 1e-4,
                 td_units: Literal["scaled", "env"] = "scaled", seed: int = 0,
                 device: torch.device | str = "cpu", layout: Layout = "group") -> None:
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self.pack = EnsemblePack([members], obs_dim, act_dim, action_high, [strategy], [weight_lr], [td_units],
                                 [seed], device, layout)
        self.members, self.n, self.strategy = list(members), self.pack.n, strategy
        self.groups = self.pack.groups

    @property
    def w_raw(self) -> np.ndarray:
        """This run's raw critic weights ``[n]``."""
        return self.pack.w_raw[0]

    @w_raw.setter
    def w_raw(self, value: np.ndarray) -> None:
        self.pack.w_raw[0] = value

    def weights(self) -> np.ndarray:
        """The current critic weights W ``[n]``."""
        return self.pack.weights()[0]

    def propose(self, obs: torch.Tensor) -> torch.Tensor:
        """Every actor's action at one state ``obs [obs_dim]``: ``[n, act]``."""
        return self.pack.propose(obs.reshape(1, -1))[0]

    def q_matrix(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``q[i, j] = Q_i(s, a_j)``, ``[n, n]``."""
        return self.pack.q_matrix(obs.reshape(1, -1), actions.unsqueeze(0))[0]

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        """The greedy ensemble action (Eq. 9) and the index of the actor that proposed it."""
        a, k = self.pack.act(np.asarray(obs).reshape(1, -1))
        return a[0], int(k[0])

    def member_action(self, obs: np.ndarray, k: int) -> np.ndarray:
        """Member k's own greedy action (alternate training mode)."""
        return self.pack.member_actions(np.asarray(obs).reshape(1, -1), [k])[0]

    def train_step(self, buffer: ReplayBuffer, gen: torch.Generator) -> int:
        """All gradient updates due after one environment step; returns the number of update rounds."""
        return self.pack.train_step(buffer, gen)

    def _weight_step(self, td: torch.Tensor) -> None:
        self.pack._weight_step(td.unsqueeze(0))

    def pop_mean_abs_td(self) -> list[float]:
        """Mean |TD error| per critic since the last call (NaN before any update), then reset."""
        return self.pack.pop_mean_abs_td()[0]

    def __getattr__(self, name: str) -> Any:
        if name == "pack":
            raise AttributeError(name)
        return getattr(self.pack, name)
