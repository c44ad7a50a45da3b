"""The SAC member update (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications", Algorithm 1,
with the automatic entropy coefficient of its Section 5), for many members at once.

A :class:`SACGroup` stacks E members like a DDPG group, with TD3's twin critics
(:class:`~wqe.rl.twin.TwinCriticGroup`):
- a tanh-Gaussian actor: the network gives the mean and ``log std`` of ``u``, ``log std`` squashed into
  [-5, 2] as CleanRL does; ``a = center + scale * tanh(u)``, ``u = mean + std * eps``, and
  ``log pi(a|s) = log N(u; mean, std) - sum log(scale (1 - tanh(u)^2) + 1e-6)`` (SAC Eq. 26, with the box);
- twin critics with Polyak-averaged targets and the soft target (SAC Eqs. 3 and 5):
  ``y = r * rs + gamma * (min_j Q'_j(s', a') - alpha log pi(a'|s'))``, ``a' ~ pi(s')``, no bootstrap past a
  termination;
- the actor step (SAC Eq. 7 with the reparameterisation of Eq. 11): ``min E[alpha log pi(a~|s) - min_j Q_j(s, a~)]``
  through the freshly updated critics;
- with ``autotune``, one Adam step on ``log alpha`` per update (SAC Eq. 18):
  ``min -log(alpha) (log pi(a~|s) + target_entropy)``, using the actor step's sample; target entropy
  ``-act_dim`` by default.

Per update, in this order: critics, actor, alpha, then the soft target update every ``interval``-th update.
In the ensemble (docs/method.md, "TD3 and SAC members"): a SAC member proposes its deterministic action
``center + scale * tanh(mean)``, scores actions with ``min(Q_1, Q_2)``, and gives W (paper Eq. 10) the TD
error ``y - min(Q_1, Q_2)(s, a)``. ``wqe.rl.reference.ReferenceSACMember`` is one member's update written with
plain modules; the tests hold the two equal.
"""

from __future__ import annotations

import math

import torch

from wqe.rl.config import MemberConfig
from wqe.rl.networks import BatchedAdam, Params, critic_forward, dense
from wqe.rl.replay import Batch
from wqe.rl.twin import TwinCriticGroup

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


class SACGroup(TwinCriticGroup):
    """E stacked SAC members. The actor's last layer has ``2 * act`` outputs (mean, log std); no actor target."""

    noise_draws = 2  # the next-state action sample of the target, and the actor step's sample

    def __init__(self, members: list[MemberConfig], indices: list[int], runs: int, actor: Params, critic: Params,
                 critic2: Params, action_scale: torch.Tensor, device: torch.device,
                 action_center: torch.Tensor | None = None, precision: str = "fp32") -> None:
        super().__init__(members, indices, runs, actor, critic, critic2, action_scale, device, action_center,
                         precision)
        self.actor_target = []  # SAC keeps no actor target
        self.mp.track({"actor_target": []})
        self.act_dim = action_scale.shape[-1]
        self.center = torch.zeros_like(action_scale) if action_center is None else action_center
        col = lambda xs: torch.tensor(xs, dtype=torch.float32, device=device).reshape(-1, 1)  # noqa: E731
        self.log_alpha = col([math.log(m.alpha) for m in members]).requires_grad_()  # [E, 1]
        self.autotune = torch.tensor([m.autotune for m in members], device=device).reshape(-1, 1)
        self.target_entropy = col([-float(self.act_dim) if m.target_entropy is None else m.target_entropy
                                   for m in members])
        self.opt_alpha = BatchedAdam([self.log_alpha], torch.tensor([m.lr_alpha for m in members], device=device))

    def _mean_log_std(self, s: torch.Tensor, shared: bool) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.mp.grad("actor")
        h = self.act(dense(s, p[0], p[1], shared))
        h = self.act(dense(h, p[2], p[3]))
        out = dense(h, p[4], p[5])
        mean, log_std = out[..., :self.act_dim], torch.tanh(out[..., self.act_dim:])
        return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)

    def propose(self, s: torch.Tensor) -> torch.Tensor:
        """Every member's deterministic action ``center + scale * tanh(mean)`` at its run's ``s [R, B, obs]``."""
        mean, _ = self._mean_log_std(s, shared=True)
        return self.center + self.action_scale * torch.tanh(mean)

    def sample(self, s: torch.Tensor, eps: torch.Tensor, shared: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised actions ``[E, B, act]`` and their log-probabilities ``[E, B]`` for noise ``eps``."""
        mean, log_std = self._mean_log_std(s, shared)
        u = mean + log_std.exp() * eps
        t = torch.tanh(u)
        log_prob = (-0.5 * eps.square() - log_std - HALF_LOG_2PI
                    - torch.log(self.action_scale * (1 - t.square()) + 1e-6)).sum(dim=-1)
        return self.center + self.action_scale * t, log_prob

    def _target(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        # SAC Eqs. 3 and 5: the soft target, with a' sampled from the current policy at s'.
        a2, log_prob2 = self.sample(b.next_obs, eps[0])
        soft = self.target_q(b.next_obs, a2) - self.log_alpha.detach().exp() * log_prob2
        return self._pm(b.rew) * self.reward_scale + self.gamma * self._pm(b.not_done) * soft

    def update(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        """One SAC gradient update of every member; returns the pre-update TD errors ``[E, B]``."""
        with torch.no_grad():
            y = self._target(b, eps)
        td = self.critic_step(b, y)

        # Actor step through the updated, frozen critics (their parameters get no gradient here).
        alpha = self.log_alpha.detach().exp()
        a_new, log_prob = self.sample(b.obs, eps[1])
        q_new = torch.minimum(critic_forward(self.critic_frozen, b.obs, a_new, self.act, shared_s=True),
                              critic_forward(self.critic2_frozen, b.obs, a_new, self.act, shared_s=True))
        actor_loss = (alpha * log_prob - q_new).mean(dim=1).sum()
        self.opt_actor.step(list(torch.autograd.grad(actor_loss, self.actor)))
        self.mp.refresh("actor")

        if bool(self.autotune.any()):
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean(dim=1).sum()
            (g,) = torch.autograd.grad(alpha_loss, [self.log_alpha])
            self.opt_alpha.step([g * self.autotune])  # a member without autotune keeps its alpha
        self.n_updates += 1
        self._soft_update("critic", "critic2")
        return td

    def alpha(self) -> torch.Tensor:
        """Every member's current entropy coefficient ``[E]``."""
        return self.log_alpha.detach().exp().reshape(-1)

    def parameters(self) -> dict[str, Params]:
        """The stacked networks by name (no actor target)."""
        return {k: v for k, v in super().parameters().items() if k != "actor_target"}

    def optimizers(self) -> dict[str, BatchedAdam]:
        """The group's Adams by name (with the entropy coefficient's)."""
        return {**super().optimizers(), "alpha": self.opt_alpha}

    def state_tensors(self) -> dict[str, Params]:
        """The networks and log alpha."""
        return {**super().state_tensors(), "log_alpha": [self.log_alpha]}
