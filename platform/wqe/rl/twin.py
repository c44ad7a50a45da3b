"""What TD3 and SAC members share: a second critic, the ``min(Q_1, Q_2)`` they trust, and the twin critic step.

:class:`TwinCriticGroup` is a :class:`~wqe.rl.ddpg.DDPGGroup` with a second stacked critic, its target and
its Adam. A twin member's score of an action, its ``q`` and its TD error for W (paper Eq. 10) all use
``min(Q_1, Q_2)`` (docs/method.md, "TD3 and SAC members"); each learner writes its own target ``_target``.
"""

from __future__ import annotations

import torch

from wqe.rl.config import MemberConfig
from wqe.rl.ddpg import DDPGGroup
from wqe.rl.networks import BatchedAdam, Params, critic_forward, critic_scores, split_w2
from wqe.rl.replay import Batch


class TwinCriticGroup(DDPGGroup):
    """E stacked members with two critics each (``critic``, ``critic2``), both regressed on one target."""

    def __init__(self, members: list[MemberConfig], indices: list[int], runs: int, actor: Params, critic: Params,
                 critic2: Params, action_scale: torch.Tensor, device: torch.device,
                 action_center: torch.Tensor | None = None, precision: str = "fp32") -> None:
        super().__init__(members, indices, runs, actor, critic, action_scale, device, action_center, precision)
        self.critic2 = [p.to(device).requires_grad_() for p in critic2]
        self.critic2_target = [p.detach().clone() for p in self.critic2]
        self.mp.track({"critic2": self.critic2, "critic2_target": self.critic2_target})
        self.critic2_frozen = self.mp.const("critic2")
        self.w2_frozen2 = split_w2(self.critic2_frozen, self.critic2[0].shape[-1])
        self.opt_critic2 = BatchedAdam(self.critic2, torch.tensor([m.lr_critic for m in members], device=device))

    def q(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``min(Q_1, Q_2)(s, a)`` of every member on its run's ``s [R, N, obs]``, ``a [R, N, act]``: ``[E, N]``."""
        return torch.minimum(super().q(s, a), critic_forward(self.mp.grad("critic2"), s, a, self.act,
                                                             shared_s=True, shared_a=True))

    def q_actions(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Every member's score ``min(Q_1, Q_2)`` at its run's one state for N actions: ``[E, N]``."""
        return torch.minimum(critic_scores(self.critic_frozen, s, a, self.act, self.w2_frozen),
                             critic_scores(self.critic2_frozen, s, a, self.act, self.w2_frozen2))

    def target_q(self, s2: torch.Tensor, a2: torch.Tensor) -> torch.Tensor:
        """``min(Q'_1, Q'_2)(s', a')`` of the target critics, ``s2`` per run and ``a2`` per member: ``[E, B]``."""
        return torch.minimum(critic_forward(self.mp.const("critic_target"), s2, a2, self.act, shared_s=True),
                             critic_forward(self.mp.const("critic2_target"), s2, a2, self.act, shared_s=True))

    @torch.no_grad()
    def td(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        """TD errors ``y - min(Q_1, Q_2)(s, a)`` on the replayed actions, without updating: ``[E, B]``."""
        return self._target(b, eps) - self.q(b.obs, b.act)

    def critic_step(self, b: Batch, y: torch.Tensor) -> torch.Tensor:
        """One Adam step of both critics toward ``y``; returns the pre-step TD errors ``y - min(Q_1, Q_2)``."""
        q1 = critic_forward(self.mp.grad("critic"), b.obs, b.act, self.act, shared_s=True, shared_a=True)
        q2 = critic_forward(self.mp.grad("critic2"), b.obs, b.act, self.act, shared_s=True, shared_a=True)
        # Each member's loss is its batch mean, summed over members (gradients stay per member).
        loss = (q1 - y).square().mean(dim=1).sum() + (q2 - y).square().mean(dim=1).sum()
        grads = torch.autograd.grad(loss, self.critic + self.critic2)
        self.opt_critic.step(list(grads[:len(self.critic)]))
        self.opt_critic2.step(list(grads[len(self.critic):]))
        self.mp.refresh("critic", "critic2")
        return (y - torch.minimum(q1, q2)).detach()

    def networks(self) -> list[Params]:
        """The online networks the group is built from (actor, critic, critic2)."""
        return [self.actor, self.critic, self.critic2]

    def parameters(self) -> dict[str, Params]:
        """The stacked networks by name."""
        return {**super().parameters(), "critic2": self.critic2, "critic2_target": self.critic2_target}

    def optimizers(self) -> dict[str, BatchedAdam]:
        """The group's Adams by name."""
        return {**super().optimizers(), "critic2": self.opt_critic2}
