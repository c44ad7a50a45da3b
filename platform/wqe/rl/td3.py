"""The TD3 member update (Fujimoto, van Hoof & Meger 2018, "Addressing Function Approximation Error in
Actor-Critic Methods", Algorithm 1), for many members at once.

A :class:`TD3Group` is a :class:`~wqe.rl.ddpg.DDPGGroup` with the paper's three changes:
- twin critics ``Q_1, Q_2`` and the clipped double-Q target (TD3 Eq. 10):
  ``y = r * rs + gamma * min_j Q'_j(s', a~)``, no bootstrap past a termination;
- target policy smoothing (TD3 Eq. 14): ``a~ = clip(mu'(s') + clip(sigma * eps, -c, c) * scale, low, high)``
  with ``eps ~ N(0, 1)``, sigma and c in action half-ranges (``target_noise``, ``noise_clip``);
- delayed updates: the actor step, ``grad -Q_1(s, mu(s))``, comes every ``policy_delay``-th critic update; the
  soft target updates every ``interval``-th gradient update (``interval = policy_delay`` by default, so with
  the actor, as in the paper).

In the ensemble (docs/method.md, "TD3 and SAC members"): a TD3 member proposes ``mu(s)``; its score of an
action is ``min(Q_1, Q_2)``, the value its own target trusts; its TD error for W (paper Eq. 10) is
``y - min(Q_1, Q_2)(s, a)`` on the replayed action. ``wqe.rl.reference.ReferenceTD3Member`` is one member's
update written with plain modules; the tests hold the two equal.
"""

from __future__ import annotations

import torch

from wqe.rl.config import MemberConfig
from wqe.rl.ddpg import DDPGGroup
from wqe.rl.networks import BatchedAdam, Params, actor_forward, critic_forward, critic_of_actions, critic_scores, split_w2
from wqe.rl.replay import Batch


class TD3Group(DDPGGroup):
    """E stacked TD3 members: a DDPG group plus a second critic, target smoothing and a delayed actor."""

    noise_draws = 1  # the target policy smoothing noise

    def __init__(self, members: list[MemberConfig], indices: list[int], runs: int, actor: Params, critic: Params,
                 critic2: Params, action_scale: torch.Tensor, device: torch.device,
                 action_center: torch.Tensor | None = None) -> None:
        super().__init__(members, indices, runs, actor, critic, action_scale, device, action_center)
        self.critic2 = [p.to(device).requires_grad_() for p in critic2]
        self.critic2_target = [p.detach().clone() for p in self.critic2]
        self.critic2_frozen = [p.detach() for p in self.critic2]
        self.w2_frozen2 = split_w2(self.critic2_frozen, self.critic2[0].shape[-1])
        self.opt_critic2 = BatchedAdam(self.critic2, torch.tensor([m.lr_critic for m in members], device=device))
        self.policy_delay = members[0].policy_delay  # part of the shape key: one value per group
        col = lambda xs: torch.tensor(xs, dtype=torch.float32, device=device).reshape(-1, 1, 1)  # noqa: E731
        self.sigma = col([m.target_noise for m in members]) * action_scale  # [E, 1, act], action units
        self.clip = col([m.noise_clip for m in members]) * action_scale
        center = torch.zeros_like(action_scale) if action_center is None else action_center
        self.low, self.high = center - action_scale, center + action_scale

    def q(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``min(Q_1, Q_2)(s, a)`` of every member on its run's ``s [R, N, obs]``, ``a [R, N, act]``: ``[E, N]``."""
        return torch.minimum(super().q(s, a), critic_forward(self.critic2, s, a, self.act, shared_s=True,
                                                             shared_a=True))

    def q_actions(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Every member's score ``min(Q_1, Q_2)`` at its run's one state for N actions: ``[E, N]``."""
        return torch.minimum(critic_scores(self.critic_frozen, s, a, self.act, self.w2_frozen),
                             critic_scores(self.critic2_frozen, s, a, self.act, self.w2_frozen2))

    def _target(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        # TD3 Eqs. 10 and 14: the clipped double-Q target at a smoothed target action.
        a2 = actor_forward(self.actor_target, b.next_obs, self.act, self.action_scale, shared=True,
                           action_center=self.action_center)
        noise = torch.maximum(torch.minimum(eps[0] * self.sigma, self.clip), -self.clip)
        a2 = torch.maximum(torch.minimum(a2 + noise, self.high), self.low)
        q2 = torch.minimum(critic_forward(self.critic_target, b.next_obs, a2, self.act, shared_s=True),
                           critic_forward(self.critic2_target, b.next_obs, a2, self.act, shared_s=True))
        return self._pm(b.rew) * self.reward_scale + self.gamma * self._pm(b.not_done) * q2

    @torch.no_grad()
    def td(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        """TD errors ``y - min(Q_1, Q_2)(s, a)`` on the replayed actions, without updating: ``[E, B]``."""
        return self._target(b, eps) - self.q(b.obs, b.act)

    def update(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        """One TD3 gradient update of every member; returns the pre-update TD errors ``[E, B]``."""
        with torch.no_grad():
            y = self._target(b, eps)
        q1 = critic_forward(self.critic, b.obs, b.act, self.act, shared_s=True, shared_a=True)
        q2 = critic_forward(self.critic2, b.obs, b.act, self.act, shared_s=True, shared_a=True)
        # Both critics regress on the one target; each member's loss is its batch mean, summed over members.
        loss = (q1 - y).square().mean(dim=1).sum() + (q2 - y).square().mean(dim=1).sum()
        grads = torch.autograd.grad(loss, self.critic + self.critic2)
        self.opt_critic.step(list(grads[:len(self.critic)]))
        self.opt_critic2.step(list(grads[len(self.critic):]))
        td = (y - torch.minimum(q1, q2)).detach()

        self.n_updates += 1
        if self.n_updates % self.policy_delay == 0:
            # The delayed actor step: ascend Q_1(s, mu(s)) through the freshly updated, frozen first critic.
            actor_loss = -critic_of_actions(self.critic_frozen, b.obs, self.propose(b.obs), self.act,
                                            self.w2_frozen).mean(dim=1).sum()
            self.opt_actor.step(list(torch.autograd.grad(actor_loss, self.actor)))
        self._soft_update(self.actor + self.critic + self.critic2,
                          self.actor_target + self.critic_target + self.critic2_target)
        return td

    def parameters(self) -> dict[str, Params]:
        """The six stacked networks by name."""
        return {**super().parameters(), "critic2": self.critic2, "critic2_target": self.critic2_target}
