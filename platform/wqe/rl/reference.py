"""The whole algorithm for one run, written plainly, CleanRL-style: one ``nn.Module`` and one
``torch.optim.Adam`` per network, the ensemble vote and the W step in a few lines each.

It is the specification the fast stacked code (``ddpg.py``, ``weights.py``, ``ensemble.py``) is tested against
(``tests/test_ensemble.py``) and the per-member loop the benchmarks measure the packs against
(``benchmarks/bench.py``). It is not used for training: it is slow on purpose, with no batching across members.

Paper equations (Garcia & Caarls): critic target and loss (3), soft target updates (4, 5), actor update (6),
per-critic softmax over the proposed actions (7), the weighted vote ``q_w = W^T Q`` (8), the argmax action
(9), the W loss ``sum_D sum_i w_i delta_i^2`` (10).
"""

from __future__ import annotations

import copy
from typing import Callable

import numpy as np
import torch
from torch import nn

from wqe.rl.config import MemberConfig


def hidden_activation(name: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """ReLU, or a real softmax over a layer's units (as Keras' 'softmax' activation did)."""
    return torch.relu if name == "relu" else (lambda x: torch.softmax(x, dim=-1))


class Actor(nn.Module):
    """mu(s) = center + scale * tanh(L3(act(L2(act(L1(s)))))), onto the action box [low, high]."""

    def __init__(self, obs_dim: int, act_dim: int, m: MemberConfig, action_high: np.ndarray,
                 action_low: np.ndarray | None = None) -> None:
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(obs_dim, m.hidden1), nn.Linear(m.hidden1, m.hidden2), \
            nn.Linear(m.hidden2, act_dim)
        self.act = hidden_activation(m.activation)
        high = np.asarray(action_high, dtype=np.float64)
        low = -high if action_low is None else np.asarray(action_low, dtype=np.float64)
        self.register_buffer("scale", torch.as_tensor((high - low) / 2, dtype=torch.float32))
        self.register_buffer("center", torch.as_tensor((high + low) / 2, dtype=torch.float32))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """The deterministic action at states ``s [..., obs]``."""
        return self.center + self.scale * torch.tanh(self.l3(self.act(self.l2(self.act(self.l1(s))))))


class Critic(nn.Module):
    """Q(s, a) = L3(act(L2([act(L1(s)), a]))): the action joins after the first layer, as the authors built it."""

    def __init__(self, obs_dim: int, act_dim: int, m: MemberConfig) -> None:
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(obs_dim, m.hidden1), nn.Linear(m.hidden1 + act_dim, m.hidden2), \
            nn.Linear(m.hidden2, 1)
        self.act = hidden_activation(m.activation)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Q values ``[...]`` of actions ``a`` at states ``s``."""
        return self.l3(self.act(self.l2(torch.cat([self.act(self.l1(s)), a], dim=-1)))).squeeze(-1)


class ReferenceMember:
    """One DDPG member: networks, target networks (exact copies at the start), one Adam each."""

    def __init__(self, m: MemberConfig, actor: Actor, critic: Critic) -> None:
        self.m, self.actor, self.critic = m, actor, critic
        self.actor_target, self.critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=m.lr_actor)
        self.critic_opt = torch.optim.Adam(critic.parameters(), lr=m.lr_critic)
        self.updates = 0

    @torch.no_grad()
    def target(self, r: torch.Tensor, s2: torch.Tensor, not_done: torch.Tensor) -> torch.Tensor:
        """Eq. 3's y = r * reward_scale + gamma * Q'(s', mu'(s')), with no bootstrap past a termination."""
        return r * self.m.reward_scale + self.m.discount * not_done * self.critic_target(s2, self.actor_target(s2))

    @torch.no_grad()
    def td(self, s: torch.Tensor, a: torch.Tensor, r: torch.Tensor, s2: torch.Tensor,
           not_done: torch.Tensor) -> torch.Tensor:
        """delta = y - Q(s, a) on the replayed actions (Eq. 10's delta), before any update."""
        return self.target(r, s2, not_done) - self.critic(s, a)

    def update(self, s: torch.Tensor, a: torch.Tensor, r: torch.Tensor, s2: torch.Tensor,
               not_done: torch.Tensor) -> None:
        """One DDPG gradient update: critic (Eq. 3), actor (Eq. 6), every interval-th time the targets (4, 5)."""
        y = self.target(r, s2, not_done)
        critic_loss = (self.critic(s, a) - y).square().mean()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        actor_loss = -self.critic(s, self.actor(s)).mean()  # through the just-updated critic
        self.actor_opt.zero_grad()
        actor_loss.backward()  # the critic's gradients are cleared before its next step
        self.actor_opt.step()

        self.updates += 1
        if self.updates % self.m.interval == 0:  # the interval counts this member's gradient updates
            with torch.no_grad():
                for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
                    for p, t in zip(net.parameters(), target.parameters()):
                        t.copy_((1 - self.m.tau) * t + self.m.tau * p)


class ReferenceEnsemble:
    """n members that vote (Eqs. 7-9) and learn W from their TD errors (Eq. 10)."""

    def __init__(self, members: list[ReferenceMember], strategy: str = "softmax_tderror",
                 weight_lr: float = 1e-4, td_units: str = "scaled") -> None:
        self.members, self.strategy, self.td_units = members, strategy, td_units
        self.w_raw = torch.zeros(len(members), dtype=torch.float64, requires_grad=True)
        self.w_opt = torch.optim.Adam([self.w_raw], lr=weight_lr)
        self.learns_w = strategy in ("tderror", "softmax_tderror") and len(members) > 1
        self.credit = [0] * len(members)

    @classmethod
    def build(cls, configs: list[MemberConfig], obs_dim: int, act_dim: int, action_high: np.ndarray,
              action_low: np.ndarray | None = None, **kw: object) -> "ReferenceEnsemble":
        """Freshly initialised members (torch's default initialisation; tests copy weights in instead)."""
        members = [ReferenceMember(m, Actor(obs_dim, act_dim, m, action_high, action_low), Critic(obs_dim, act_dim, m))
                   for m in configs]
        return cls(members, **kw)  # type: ignore[arg-type]

    def weights(self) -> torch.Tensor:
        """W = softmax(W_raw) (Eq. 8); uniform for the average strategies."""
        return torch.softmax(self.w_raw.detach(), dim=0)

    @torch.no_grad()
    def q_matrix(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every actor's proposal at one state ``s [obs]``, ``[n, act]``, and ``q[i, j] = Q_i(s, a_j)``."""
        actions = torch.stack([mem.actor(s) for mem in self.members])
        q = torch.stack([mem.critic(s.expand(len(actions), -1), actions) for mem in self.members])
        return actions, q

    def scores(self, q: torch.Tensor) -> torch.Tensor:
        """One score per proposed action (finite Q assumed): Eq. 7's softmax per critic, Eq. 8's W^T Q."""
        q = q.double()
        if self.strategy in ("softmax_average", "softmax_tderror"):
            q = torch.softmax(q, dim=1)  # Eq. 7: each critic as a softmax policy over the n proposals
        w = self.weights() if self.learns_w else torch.full((len(self.members),), 1 / len(self.members),
                                                            dtype=torch.float64)
        return w @ q  # Eq. 8

    def act(self, s: torch.Tensor) -> tuple[torch.Tensor, int]:
        """Eq. 9: the proposal of the actor whose action scores highest."""
        actions, q = self.q_matrix(s)
        z = int(torch.argmax(self.scores(q)))
        return actions[z], z

    def train_step(self, sample: Callable[[int], tuple[torch.Tensor, ...]]) -> int:
        """The update rounds due after one env step; ``sample(b)`` returns b replayed (s, a, r, s', not_done).

        Member i makes replay_steps_i / minibatch_i updates per step (a credit counter keeps fractions). Each
        round draws one minibatch of the largest batch; member i uses its first minibatch_i rows, and W learns
        from every member's TD errors on the first min(minibatch) rows, computed before the round's updates."""
        due = []
        for i, mem in enumerate(self.members):
            self.credit[i] += mem.m.replay_steps
            due.append(self.credit[i] // mem.m.minibatch)
            self.credit[i] -= due[-1] * mem.m.minibatch
        b_max = max(mem.m.minibatch for mem in self.members)
        b_min = min(mem.m.minibatch for mem in self.members)
        for r in range(max(due)):
            batch = sample(b_max)
            deltas = []
            for i, mem in enumerate(self.members):
                head = [x[:mem.m.minibatch] for x in batch]
                delta = mem.td(*head)[:b_min]
                if self.td_units == "env":
                    delta = delta / mem.m.reward_scale
                deltas.append(delta)
                if r < due[i]:
                    mem.update(*head)
            if self.learns_w:
                # Eq. 10: L(W_raw) = sum over rows and critics of w_i delta_i^2; no gradient into the critics.
                loss = (torch.softmax(self.w_raw, dim=0) * torch.stack(deltas).double().square().sum(dim=1)).sum()
                self.w_opt.zero_grad()
                loss.backward()
                self.w_opt.step()
        return max(due)
