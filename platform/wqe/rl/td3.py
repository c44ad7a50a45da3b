"""The TD3 member update (Fujimoto, van Hoof & Meger 2018, "Addressing Function Approximation Error in
Actor-Critic Methods", Algorithm 1), for many members at once.

A :class:`TD3Group` is a DDPG group with the paper's three changes (the twin critics are
:class:`~wqe.rl.twin.TwinCriticGroup`, shared with SAC):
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
from wqe.rl.networks import Params, actor_forward, critic_of_actions
from wqe.rl.replay import Batch
from wqe.rl.twin import TwinCriticGroup


class TD3Group(TwinCriticGroup):
    """E stacked TD3 members: twin critics, target smoothing and a delayed actor."""

    noise_draws = 1  # the target policy smoothing noise

    def __init__(self, members: list[MemberConfig], indices: list[int], runs: int, actor: Params, critic: Params,
                 critic2: Params, action_scale: torch.Tensor, device: torch.device,
                 action_center: torch.Tensor | None = None, precision: str = "fp32") -> None:
        super().__init__(members, indices, runs, actor, critic, critic2, action_scale, device, action_center,
                         precision)
        self.policy_delay = members[0].policy_delay  # part of the shape key: one value per group
        col = lambda xs: torch.tensor(xs, dtype=torch.float32, device=device).reshape(-1, 1, 1)  # noqa: E731
        self.sigma = col([m.target_noise for m in members]) * action_scale  # [E, 1, act], action units
        self.clip = col([m.noise_clip for m in members]) * action_scale
        center = torch.zeros_like(action_scale) if action_center is None else action_center
        self.low, self.high = center - action_scale, center + action_scale

    def _target(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        # TD3 Eqs. 10 and 14: the clipped double-Q target at a smoothed target action.
        a2 = actor_forward(self.mp.const("actor_target"), b.next_obs, self.act, self.action_scale, shared=True,
                           action_center=self.action_center)
        noise = torch.maximum(torch.minimum(eps[0] * self.sigma, self.clip), -self.clip)
        a2 = torch.maximum(torch.minimum(a2 + noise, self.high), self.low)
        return self._pm(b.rew) * self.reward_scale + self.gamma * self._pm(b.not_done) * self.target_q(b.next_obs, a2)

    def update(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        """One TD3 gradient update of every member; returns the pre-update TD errors ``[E, B]``."""
        with torch.no_grad():
            y = self._target(b, eps)
        td = self.critic_step(b, y)  # both critics regress on the one target
        self.n_updates += 1
        if self.n_updates % self.policy_delay == 0:
            # The delayed actor step: ascend Q_1(s, mu(s)) through the freshly updated, frozen first critic.
            actor_loss = -critic_of_actions(self.critic_frozen, b.obs, self.propose(b.obs), self.act,
                                            self.w2_frozen).mean(dim=1).sum()
            self.opt_actor.step(list(torch.autograd.grad(actor_loss, self.actor)))
            self.mp.refresh("actor")
        self._soft_update("actor", "critic", "critic2")
        return td
