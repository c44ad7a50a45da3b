"""The DDPG member update (paper Section 2.1, Eqs. 3-6), for many members at once.

A :class:`DDPGGroup` is every member that shares one network architecture and update schedule, across the R
runs of a pack: one stacked tensor program of ``E = R * e`` members (run-major), each member its own matrix in
the batched products, with per-member learning rates, tau, discount and reward scale as tensors. Read
:meth:`DDPGGroup.update` top to bottom for one DDPG step; ``wqe.rl.reference.ReferenceMember`` is the same step
written for one member with plain modules, and the tests hold the two equal.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from wqe.rl.config import MemberConfig
from wqe.rl.networks import (BatchedAdam, Params, Precision, activation, actor_forward, critic_forward,
                             critic_of_actions, critic_scores, per_member, split_w2)
from wqe.rl.replay import Batch


def _col(values: list[float], device: torch.device) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32, device=device).reshape(-1, 1)


class DDPGGroup:
    """E = R * e members of one program, stacked run-major: parameters ``[E, ...]``, hyperparameters ``[E, 1]``.

    ``indices`` are the e members' positions within a run. Inputs marked per run (``[R, B, ...]``) are shared
    by each run's e members; see :func:`wqe.rl.networks.dense`.

    The interface every learner group has (``wqe/rl/td3.py``, ``wqe/rl/sac.py``): ``propose`` (the deterministic
    actions the ensemble votes on), ``q_actions`` (the score a member gives candidate actions), ``td`` and
    ``update`` (the member's own TD errors, which W learns from, Eq. 10). ``noise_draws`` standard-normal
    tensors ``[E, B, act]`` come with every ``td``/``update`` call (none for DDPG); the pack draws them from
    each run's own stream so that a run's numbers do not depend on its pack-mates.

    Forward passes read the networks through ``self.mp`` (:class:`~wqe.rl.networks.Precision`): the fp32
    parameters themselves, or with ``precision = "bf16"`` their bf16 copies, refreshed after every update.
    """

    noise_draws = 0

    def __init__(self, members: list[MemberConfig], indices: list[int], runs: int, actor: Params, critic: Params,
                 action_scale: torch.Tensor, device: torch.device, action_center: torch.Tensor | None = None,
                 precision: str = "fp32") -> None:
        self.members, self.indices, self.runs = members, indices, runs
        self.e = len(indices)
        self.batch, self.replay_steps = members[0].minibatch, members[0].replay_steps
        self.act = activation(members[0].activation)
        self.action_scale, self.action_center = action_scale, action_center
        self.actor = [p.to(device).requires_grad_() for p in actor]
        self.critic = [p.to(device).requires_grad_() for p in critic]
        # Target networks start as exact copies (the authors' code initialised them independently: docs/upstream-code.md B5).
        self.actor_target = [p.detach().clone() for p in self.actor]
        self.critic_target = [p.detach().clone() for p in self.critic]
        self.mp = Precision(precision)
        self.mp.track({"actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
                       "critic_target": self.critic_target})
        # The critic without autograd (Adam updates the parameters in place, so the views stay current).
        self.critic_frozen = self.mp.const("critic")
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
        return actor_forward(self.mp.grad("actor"), s, self.act, self.action_scale, shared=True,
                             action_center=self.action_center)

    def q(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Every member's critic on its run's ``s [R, N, obs]`` and ``a [R, N, act]``: ``[E, N]``."""
        return critic_forward(self.mp.grad("critic"), s, a, self.act, shared_s=True, shared_a=True)

    def q_actions(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Every member's critic at its run's one state ``s [R, 1, obs]`` for N actions ``a [R, N, act]``: ``[E, N]``."""
        return critic_scores(self.critic_frozen, s, a, self.act, self.w2_frozen)

    def _target(self, b: Batch) -> torch.Tensor:
        # Eq. 3: y = r * rs_i + gamma_i * Q'_i(s', mu'_i(s')), no bootstrap past a true termination.
        a2 = actor_forward(self.mp.const("actor_target"), b.next_obs, self.act, self.action_scale, shared=True,
                           action_center=self.action_center)
        q2 = critic_forward(self.mp.const("critic_target"), b.next_obs, a2, self.act, shared_s=True)
        return self._pm(b.rew) * self.reward_scale + self.gamma * self._pm(b.not_done) * q2

    @torch.no_grad()
    def td(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        """TD errors ``y - Q(s, a)`` on the replayed actions, without updating: ``[E, B]``."""
        return self._target(b) - self.q(b.obs, b.act)

    def update(self, b: Batch, eps: tuple[torch.Tensor, ...] = ()) -> torch.Tensor:
        """One DDPG gradient update of every member on its run's ``b``; returns the pre-update TD errors ``[E, B]``."""
        with torch.no_grad():
            y = self._target(b)
        q = self.q(b.obs, b.act)
        # Sum over members of each member's batch-mean squared error: gradients stay per member.
        critic_loss = (q - y).square().mean(dim=1).sum()
        self.opt_critic.step(list(torch.autograd.grad(critic_loss, self.critic)))
        self.mp.refresh("critic")
        td = (y - q).detach()

        # Actor step (Eq. 6): ascend Q_i(s, mu_i(s)) through the freshly updated, frozen critic.
        actor_loss = -critic_of_actions(self.critic_frozen, b.obs, self.propose(b.obs), self.act,
                                        self.w2_frozen).mean(dim=1).sum()
        self.opt_actor.step(list(torch.autograd.grad(actor_loss, self.actor)))
        self.mp.refresh("actor")

        self.n_updates += 1
        self._soft_update("actor", "critic")
        return td

    def _soft_update(self, *names: str) -> None:
        # Eqs. 4-5: theta' <- theta' + tau (theta - theta') for the members whose interval is due.
        due = self.n_updates % self.intervals == 0
        if due.any():
            nets = self.parameters()
            online = [p for n in names for p in nets[n]]
            targets = [p for n in names for p in nets[n + "_target"]]
            rate = (self.tau * torch.from_numpy(due.astype(np.float32)).to(self.tau.device)).reshape(-1, 1, 1)
            with torch.no_grad():
                # One pass per tensor (lerp: t + rate (o - t)); a member not due has rate 0 and keeps its target.
                # Three foreach passes with a temporary took 3.4x as long (benchmarks/README.md).
                for o, t in zip(online, targets):
                    t.lerp_(o, rate)
            self.mp.refresh(*(n + "_target" for n in names))

    def networks(self) -> list[Params]:
        """The online networks the group is built from, in its constructor's order (actor, critic)."""
        return [self.actor, self.critic]

    def keep(self, rows: Sequence[int], runs: int) -> DDPGGroup:
        """A group of only the member rows ``rows`` (in this order), stacked for ``runs`` runs, each row with its
        whole learning state (networks, targets, Adam moments, the update counters): what the pack keeps of
        this program when runs leave it. Every member is its own matrix, so the kept rows go on exactly as
        they would have in the larger stack."""
        nets = [[p.detach()[list(rows)] for p in ps] for ps in self.networks()]
        group = type(self)([self.members[j] for j in rows], self.indices, runs, *nets, self.action_scale,
                           self.actor[0].device, self.action_center, precision=self.mp.name)
        for new, old in enumerate(rows):
            group.load_row_state(new, self.row_state(old))
        group.loaded()
        return group

    def parameters(self) -> dict[str, Params]:
        """The four stacked networks by name."""
        return {"actor": self.actor, "critic": self.critic,
                "actor_target": self.actor_target, "critic_target": self.critic_target}

    def optimizers(self) -> dict[str, BatchedAdam]:
        """The group's Adams by name."""
        return {"actor": self.opt_actor, "critic": self.opt_critic}

    def state_tensors(self) -> dict[str, Params]:
        """Every stacked tensor that learning changes (networks, and e.g. SAC's log alpha), by name."""
        return self.parameters()

    def row_state(self, row: int) -> dict[str, Any]:
        """One member's whole learning state (its networks, targets and Adam moments; the group's update
        counters, which every member of the group shares): what a checkpoint keeps of it."""
        return {"tensors": {k: [p.detach()[row].clone() for p in ps] for k, ps in self.state_tensors().items()},
                "adam": {k: opt.row_state(row) for k, opt in self.optimizers().items()},
                "n_updates": self.n_updates, "credit": self.credit}

    @torch.no_grad()
    def load_row_state(self, row: int, state: dict[str, Any]) -> None:
        """Put one member's saved state back into its row, in place. The caller refreshes the precision
        copies once every row is loaded (:meth:`loaded`)."""
        for k, ps in self.state_tensors().items():
            saved = state["tensors"][k]
            if len(saved) != len(ps) or any(s.shape != p.shape[1:] for s, p in zip(saved, ps)):
                raise ValueError(f"checkpoint does not fit this member: its {k} has other shapes")
            for p, s in zip(ps, saved):
                p.detach()[row].copy_(s)
        for k, opt in self.optimizers().items():
            opt.load_row_state(row, state["adam"][k])
        self.n_updates, self.credit = int(state["n_updates"]), int(state["credit"])

    def loaded(self) -> None:
        """After loading rows: refresh the low-precision copies from the loaded masters."""
        self.mp.refresh_all()
