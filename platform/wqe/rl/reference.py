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


@torch.no_grad()
def soft_update(tau: float, *pairs: tuple[nn.Module, nn.Module]) -> None:
    """Eqs. 4-5: theta' <- (1 - tau) theta' + tau theta for each (network, target) pair."""
    for net, target in pairs:
        for p, t in zip(net.parameters(), target.parameters()):
            t.copy_((1 - tau) * t + tau * p)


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
            soft_update(self.m.tau, (self.actor, self.actor_target), (self.critic, self.critic_target))


def fit_twin_critics(member: "ReferenceTD3Member | ReferenceSACMember", s: torch.Tensor, a: torch.Tensor,
                     y: torch.Tensor) -> None:
    """One Adam step of both critics of a TD3 or SAC member toward the one target y (sum of their MSEs)."""
    loss = (member.critic1(s, a) - y).square().mean() + (member.critic2(s, a) - y).square().mean()
    member.critic1_opt.zero_grad()
    member.critic2_opt.zero_grad()
    loss.backward()
    member.critic1_opt.step()
    member.critic2_opt.step()


class ReferenceTD3Member:
    """One TD3 member (Fujimoto et al. 2018), CleanRL's td3_continuous_action.py update with the noise passed in.

    ``eps`` is the standard-normal draw of the target policy smoothing noise ``[B, act]``.
    """

    def __init__(self, m: MemberConfig, actor: Actor, critic1: Critic, critic2: Critic) -> None:
        self.m, self.actor, self.critic1, self.critic2 = m, actor, critic1, critic2
        self.actor_target = copy.deepcopy(actor)
        self.critic1_target, self.critic2_target = copy.deepcopy(critic1), copy.deepcopy(critic2)
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=m.lr_actor)
        # one Adam per critic (CleanRL has one over both; Adam is per parameter, so the two are the same)
        self.critic1_opt = torch.optim.Adam(critic1.parameters(), lr=m.lr_critic)
        self.critic2_opt = torch.optim.Adam(critic2.parameters(), lr=m.lr_critic)
        self.updates = 0

    def q(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The member's score of actions: min(Q_1, Q_2)."""
        return torch.minimum(self.critic1(s, a), self.critic2(s, a))

    @torch.no_grad()
    def target(self, r: torch.Tensor, s2: torch.Tensor, not_done: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Clipped double-Q target at the smoothed target action."""
        scale, center = self.actor.scale, self.actor.center
        noise = (eps * self.m.target_noise).clamp(-self.m.noise_clip, self.m.noise_clip) * scale
        a2 = (self.actor_target(s2) + noise).clamp(center - scale, center + scale)
        q2 = torch.minimum(self.critic1_target(s2, a2), self.critic2_target(s2, a2))
        return r * self.m.reward_scale + self.m.discount * not_done * q2

    @torch.no_grad()
    def td(self, s, a, r, s2, not_done, eps) -> torch.Tensor:  # noqa: ANN001
        """y - min(Q_1, Q_2)(s, a): the TD error W learns from."""
        return self.target(r, s2, not_done, eps) - self.q(s, a)

    def update(self, s, a, r, s2, not_done, eps) -> None:  # noqa: ANN001
        """Both critics toward y; every policy_delay-th time the actor; every interval-th time the targets."""
        fit_twin_critics(self, s, a, self.target(r, s2, not_done, eps))
        self.updates += 1
        if self.updates % self.m.policy_delay == 0:
            actor_loss = -self.critic1(s, self.actor(s)).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
        if self.updates % self.m.interval == 0:
            soft_update(self.m.tau, (self.actor, self.actor_target), (self.critic1, self.critic1_target),
                        (self.critic2, self.critic2_target))


class SACActor(nn.Module):
    """The tanh-Gaussian policy: L3 gives mean and log std of u; a = center + scale * tanh(u) (CleanRL's)."""

    def __init__(self, obs_dim: int, act_dim: int, m: MemberConfig, action_high: np.ndarray,
                 action_low: np.ndarray | None = None) -> None:
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(obs_dim, m.hidden1), nn.Linear(m.hidden1, m.hidden2), \
            nn.Linear(m.hidden2, 2 * act_dim)
        self.act, self.act_dim = hidden_activation(m.activation), act_dim
        high = np.asarray(action_high, dtype=np.float64)
        low = -high if action_low is None else np.asarray(action_low, dtype=np.float64)
        self.register_buffer("scale", torch.as_tensor((high - low) / 2, dtype=torch.float32))
        self.register_buffer("center", torch.as_tensor((high + low) / 2, dtype=torch.float32))

    def forward(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std (squashed into [-5, 2]) of the Gaussian over u."""
        out = self.l3(self.act(self.l2(self.act(self.l1(s)))))
        mean, log_std = out[..., :self.act_dim], torch.tanh(out[..., self.act_dim:])
        return mean, -5.0 + 0.5 * (2.0 - -5.0) * (log_std + 1)

    def sample(self, s: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action for noise eps and its log-probability (with the tanh correction)."""
        mean, log_std = self(s)
        normal = torch.distributions.Normal(mean, log_std.exp())
        u = mean + log_std.exp() * eps
        t = torch.tanh(u)
        log_prob = (normal.log_prob(u) - torch.log(self.scale * (1 - t.pow(2)) + 1e-6)).sum(-1)
        return self.center + self.scale * t, log_prob

    def deterministic(self, s: torch.Tensor) -> torch.Tensor:
        """The squashed mean: what the member proposes to the ensemble."""
        return self.center + self.scale * torch.tanh(self(s)[0])


class ReferenceSACMember:
    """One SAC member (Haarnoja et al. 2018), CleanRL's sac_continuous_action.py update with the noise passed
    in: ``eps = (eps_next, eps_actor)``, standard-normal ``[B, act]`` each. Order: critics, actor, alpha."""

    def __init__(self, m: MemberConfig, actor: SACActor, critic1: Critic, critic2: Critic) -> None:
        self.m, self.actor, self.critic1, self.critic2 = m, actor, critic1, critic2
        self.critic1_target, self.critic2_target = copy.deepcopy(critic1), copy.deepcopy(critic2)
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=m.lr_actor)
        self.critic1_opt = torch.optim.Adam(critic1.parameters(), lr=m.lr_critic)
        self.critic2_opt = torch.optim.Adam(critic2.parameters(), lr=m.lr_critic)
        self.log_alpha = torch.tensor([float(np.log(m.alpha))], requires_grad=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=m.lr_alpha)
        self.target_entropy = -float(actor.act_dim) if m.target_entropy is None else m.target_entropy
        self.updates = 0

    def q(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The member's score of actions: min(Q_1, Q_2)."""
        return torch.minimum(self.critic1(s, a), self.critic2(s, a))

    @torch.no_grad()
    def target(self, r, s2, not_done, eps_next) -> torch.Tensor:  # noqa: ANN001
        """The soft target r * rs + gamma (min Q'(s', a') - alpha log pi(a'|s')), a' ~ pi(s')."""
        a2, log_prob2 = self.actor.sample(s2, eps_next)
        q2 = torch.minimum(self.critic1_target(s2, a2), self.critic2_target(s2, a2))
        return r * self.m.reward_scale + self.m.discount * not_done * (q2 - self.log_alpha.exp() * log_prob2)

    @torch.no_grad()
    def td(self, s, a, r, s2, not_done, eps) -> torch.Tensor:  # noqa: ANN001
        """y - min(Q_1, Q_2)(s, a): the TD error W learns from."""
        return self.target(r, s2, not_done, eps[0]) - self.q(s, a)

    def update(self, s, a, r, s2, not_done, eps) -> None:  # noqa: ANN001
        """Critics toward the soft target, the actor through them, alpha toward the target entropy."""
        fit_twin_critics(self, s, a, self.target(r, s2, not_done, eps[0]))

        alpha = self.log_alpha.exp().detach()
        a_new, log_prob = self.actor.sample(s, eps[1])
        actor_loss = (alpha * log_prob - torch.minimum(self.critic1(s, a_new), self.critic2(s, a_new))).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()

        if self.m.autotune:
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad()
            alpha_loss.backward()
            self.alpha_opt.step()
        self.updates += 1
        if self.updates % self.m.interval == 0:
            soft_update(self.m.tau, (self.critic1, self.critic1_target), (self.critic2, self.critic2_target))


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
