"""The Online Weighted Q-Ensemble (paper Section 3) of R runs in lockstep: acting and the update rounds.

Where each part of the paper lives:
- the DDPG member update, Eqs. 3-6: ``wqe/rl/ddpg.py`` (:class:`~wqe.rl.ddpg.DDPGGroup`);
- the vote, Eqs. 7-9: ``wqe/aggregation.py`` (scores), called by :meth:`EnsemblePack.act` here;
- the critic weights, Eq. 10: ``wqe/rl/weights.py`` (:class:`~wqe.rl.weights.CriticWeights`);
- stacking members into programs: ``wqe/rl/layout.py``; one readable per-member version of it all:
  ``wqe/rl/reference.py``.

:class:`EnsemblePack` holds the ensembles of R independent runs that train in lockstep in one process; every
run has its own members, replay buffer rows, W and aggregation strategy. :class:`OneRunEnsemble` is one run's
face of a pack of one.

Update schedule, per environment step (docs/upstream-code.md, "DDPG members", with the authors' bugs fixed):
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
from wqe.rl.ddpg import DDPGGroup
from wqe.rl.hardware import warn_if_emulated
from wqe.rl.layout import Layout, Program, ShapeKey, init_networks, mixed_programs, shape_key, stacked_programs
from wqe.rl.networks import PRECISIONS
from wqe.rl.sac import SACGroup
from wqe.rl.td3 import TD3Group
from wqe.rl.replay import Batch, ReplayBuffer
from wqe.rl.weights import CriticWeights

__all__ = ["EnsemblePack", "OneRunEnsemble", "Layout", "ShapeKey", "shape_key"]

#: The learner of each member algorithm (one module each: ddpg.py, td3.py, sac.py).
LEARNERS: dict[str, type[DDPGGroup]] = {"ddpg": DDPGGroup, "td3": TD3Group, "sac": SACGroup}


def check_mixable(members: Sequence[Sequence[MemberConfig]]) -> None:
    """Raise unless runs of different ensembles can share one pack: DDPG members only, the same number of
    members per run, and the same smallest minibatch (the rows every critic's TD error for W comes from)."""
    if len({len(ms) for ms in members}) > 1:
        raise ValueError("runs packed together need the same number of members")
    if any(m.algo != "ddpg" for ms in members for m in ms):
        raise ValueError("runs of different ensembles pack together only with DDPG members; TD3 and SAC members "
                         "pack with runs of their own ensemble")
    if len({min(m.minibatch for m in ms) for ms in members}) > 1:
        raise ValueError("runs of different ensembles packed together need the same smallest minibatch")


class EnsemblePack:
    """The ensembles of R runs in lockstep: each acts by a scored vote of its critics (Eq. 7-9), learns W (Eq. 10).

    Every run has the same member shapes position by position (its hyperparameters may differ), its own
    initialisation seed, aggregation strategy, W learning rate and TD units. A run's numbers depend only on
    its own seeds: the stacked programs compute every member separately.
    """

    def __init__(self, members: Sequence[Sequence[MemberConfig]], obs_dim: int, act_dim: int,
                 action_high: np.ndarray, strategies: Sequence[str], weight_lrs: Sequence[float],
                 td_units: Sequence[str], seeds: Sequence[int], device: torch.device | str = "cpu",
                 layout: Layout = "group", action_low: np.ndarray | None = None,
                 noise_seeds: Sequence[tuple[int, int]] | None = None, precision: str = "fp32") -> None:
        runs = len(members)
        if runs == 0 or not members[0]:
            raise ValueError("an ensemble needs at least one member")
        shapes = [shape_key(m) for m in members[0]]
        #: Runs of one ensemble have the same shapes position by position (the common case). A pack across
        #: ensembles ("mixed") stacks, per shape, whichever members of whichever runs have it.
        self.mixed = any([shape_key(m) for m in ms] != shapes for ms in members)
        if self.mixed:
            check_mixable(members)
            if layout != "group":
                raise ValueError("runs of different ensembles pack with layout 'group' only")
        if not len(strategies) == len(weight_lrs) == len(td_units) == len(seeds) == runs:
            raise ValueError("one strategy, weight_lr, td_units and seed per run")
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}: choose {' or '.join(PRECISIONS)}")
        if precision == "bf16":
            warn_if_emulated(device)  # one line per process, however many packs follow
        if layout not in ("group", "pad"):
            raise ValueError(f"unknown layout {layout!r}: choose group or pad")
        if not all(u in ("scaled", "env") for u in td_units):
            raise ValueError(f"td_units must be scaled or env, got {list(td_units)}")
        self.runs, self.members, self.n = runs, [list(ms) for ms in members], len(shapes)
        self.strategies = [aggregation.check_strategy(s) for s in strategies]
        self.device = torch.device(device)
        high = np.asarray(action_high, dtype=np.float64)
        low = -high if action_low is None else np.asarray(action_low, dtype=np.float64)
        if not (np.isfinite(low).all() and np.isfinite(high).all() and (high > low).all()):
            raise ValueError(f"the action box needs finite bounds with low < high, got low {low}, high {high}")
        tensor = lambda x: torch.as_tensor(x, dtype=torch.float32, device=self.device)  # noqa: E731
        self.action_scale = tensor((high - low) / 2)  # == high for a symmetric box
        self.action_center = tensor((high + low) / 2) if np.any(high + low != 0) else None

        inits = [init_networks(ms, seed, obs_dim, act_dim) for ms, seed in zip(members, seeds)]
        if self.mixed:
            self._build(mixed_programs(members, inits), precision)
        else:
            self._build(stacked_programs(members, inits, layout, obs_dim, act_dim), precision)
        # Per-run streams of the TD3/SAC noise: the learners' draws, and SAC's samples when it acts alone.
        streams = noise_seeds if noise_seeds is not None else [(int(s) + 1, int(s) + 2) for s in seeds]
        self.noise_gens = [torch.Generator().manual_seed(int(a)) for a, _ in streams]
        self.sample_gens = [torch.Generator().manual_seed(int(b)) for _, b in streams]
        self.act_dim = act_dim
        self.batch_max = max(m.minibatch for m in members[0])
        self.batch_min = min(m.minibatch for m in members[0])
        self.batch_max_runs = [max(m.minibatch for m in ms) for ms in members]
        self.reward_scale = torch.tensor([[m.reward_scale for m in ms] for ms in members], dtype=torch.float32,
                                         device=self.device).unsqueeze(-1)  # [R, n, 1]
        self.env_units = torch.tensor([u == "env" for u in td_units], device=self.device)
        self.any_env_units = "env" in td_units
        self.critic_weights = CriticWeights(self.strategies, self.n, weight_lrs)
        self._by_strategy = self._strategy_rows()

    def _strategy_rows(self) -> dict[str, np.ndarray]:
        # The runs of each strategy (acting chooses per strategy, Eq. 9).
        return {s: np.array([r for r in range(self.runs) if self.strategies[r] == s])
                for s in dict.fromkeys(self.strategies)}

    def _build(self, programs: list[Program], precision: str) -> None:
        """Each program's learner group, and where each member's rows live."""
        self._index([LEARNERS[p.configs[0].algo](p.configs, p.indices, p.runs, *p.nets, self.action_scale,
                                                 self.device, self.action_center, precision=precision)
                     for p in programs], [p.rows for p in programs])

    def _index(self, groups: list[DDPGGroup], program_rows: list[list[tuple[int, int]]]) -> None:
        """Take ``groups`` as the pack's programs, ``program_rows[k]`` the (run, member) of each row of group k."""
        self.groups = groups
        self._program_rows = program_rows
        #: (run, member) -> (program, row in it): where each member's state lives (checkpoints).
        self._member_rows = {ri: (k, row) for k, rows in enumerate(program_rows) for row, ri in enumerate(rows)}
        if not self.mixed:
            order = [i for g in self.groups for i in g.indices]
            self.inverse = torch.as_tensor(np.argsort(order), device=self.device)  # grouped rows -> member order
            return
        # A pack across ensembles: a program's inputs are gathered per row (:meth:`_in`), and its outputs put
        # back in (run, member) order through the rows' positions in program order.
        self._row_runs = [torch.as_tensor([r for r, _ in rows], device=self.device) for rows in program_rows]
        self._row_runs_np = [rr.cpu().numpy() for rr in self._row_runs]
        position = {ri: j for j, ri in enumerate(ri for rows in program_rows for ri in rows)}
        self._perm = torch.as_tensor([position[(r, i)] for r in range(self.runs) for i in range(self.n)],
                                     device=self.device)
        # The programs holding each run's members: a run's update rounds per step are the most any of them asks.
        self._programs_of = [sorted({k for k, rr in enumerate(self._row_runs_np) if r in rr})
                             for r in range(self.runs)]

    def keep(self, runs: Sequence[int]) -> None:
        """Keep only the runs ``runs`` (pack rows, increasing): the other runs' members leave every program
        (networks, targets, Adam moments), with their W, noise streams and hyperparameters; a program left
        without rows (a pack across ensembles) goes. The kept runs go on exactly as before, since a run's
        numbers never depend on its pack-mates; they become rows ``0..len(runs)-1``."""
        keep = [int(r) for r in runs]
        if not keep or keep != sorted(set(keep)) or keep[-1] >= self.runs:
            raise ValueError(f"runs to keep must be increasing rows of the pack's {self.runs}, got {keep}")
        new = {r: j for j, r in enumerate(keep)}
        groups, program_rows = [], []
        for g, rows in zip(self.groups, self._program_rows):
            kept = [j for j, (r, _) in enumerate(rows) if r in new]
            if kept:
                same = len(kept) == len(rows)  # a program of a pack across ensembles may lose no row
                groups.append(g if same else g.keep(kept, len(kept) if self.mixed else len(keep)))
                program_rows.append([(new[rows[j][0]], rows[j][1]) for j in kept])
        self.runs = len(keep)
        self.members, self.strategies = [self.members[r] for r in keep], [self.strategies[r] for r in keep]
        self.noise_gens, self.sample_gens = [self.noise_gens[r] for r in keep], [self.sample_gens[r] for r in keep]
        self.batch_max_runs = [self.batch_max_runs[r] for r in keep]
        self.reward_scale, self.env_units = self.reward_scale[keep], self.env_units[keep]
        self.any_env_units = bool(self.env_units.any())
        self.critic_weights.keep(keep)
        self._by_strategy = self._strategy_rows()
        self._index(groups, program_rows)

    # ----------------------------------------------------------------------------------------------- acting
    @property
    def w_raw(self) -> np.ndarray:
        """Every run's raw critic weights ``[R, n]`` (Eq. 8: W = softmax(W_raw))."""
        return self.critic_weights.w_raw

    @w_raw.setter
    def w_raw(self, value: np.ndarray) -> None:
        self.critic_weights.w_raw = value

    def weights(self) -> np.ndarray:
        """Every run's current critic weights W ``[R, n]`` (uniform for the average strategies)."""
        return self.critic_weights.weights()

    def _rows(self, parts: list[torch.Tensor]) -> torch.Tensor:
        # Group outputs [E_g, ...] -> [R, n, ...] in member order.
        runs = self.runs
        if self.mixed:
            return torch.cat(parts)[self._perm].reshape(runs, self.n, *parts[0].shape[1:])
        return torch.cat([p.reshape(runs, g.e, *p.shape[1:]) for p, g in zip(parts, self.groups)], dim=1)[:, self.inverse]

    def _in(self, x: torch.Tensor, k: int) -> torch.Tensor:
        # A per-run input [R, ...] as program k sees it: as it is, or (a pack across ensembles) one row per member.
        return x.index_select(0, self._row_runs[k]) if self.mixed else x

    def _batch_in(self, b: Batch, k: int) -> Batch:
        return Batch(*(self._in(t, k) for t in (b.obs, b.act, b.rew, b.next_obs, b.not_done))) if self.mixed else b

    @torch.no_grad()
    def propose(self, obs: torch.Tensor) -> torch.Tensor:
        """Every actor's action at each run's state ``obs [R, obs_dim]``: ``[R, n, act]`` in member order."""
        s = obs.reshape(self.runs, 1, -1)
        return self._rows([g.propose(self._in(s, k))[:, 0] for k, g in enumerate(self.groups)])

    @torch.no_grad()
    def q_matrix(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``q[r, i, j] = Q_i(s_r, a_j)``: every critic of run r scores every action it proposed, ``[R, n, n]``."""
        s = obs.reshape(self.runs, 1, -1)
        return self._rows([g.q_actions(self._in(s, k), self._in(actions, k)) for k, g in enumerate(self.groups)])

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
    def member_actions(self, obs: np.ndarray, k: Sequence[int], explore: bool = False) -> np.ndarray:
        """Member ``k[r]``'s own action in each run r (alternate training mode): ``[R, act]``. Greedy, except
        that with ``explore`` a SAC member samples its policy (its own exploration), from each run's stream."""
        s = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if not explore or not any(isinstance(g, SACGroup) for g in self.groups):
            return self._safe(self.propose(s).cpu().numpy()[np.arange(self.runs), np.asarray(k)])
        s1 = s.reshape(self.runs, 1, -1)
        parts = []
        for g in self.groups:
            if isinstance(g, SACGroup):
                eps = torch.cat([torch.randn(g.e, 1, self.act_dim, generator=gen) for gen in self.sample_gens])
                parts.append(g.sample(s1, eps.to(self.device))[0][:, 0])
            else:
                parts.append(g.propose(s1)[:, 0])
        return self._safe(self._rows(parts).cpu().numpy()[np.arange(self.runs), np.asarray(k)])

    @staticmethod
    def _safe(a: np.ndarray) -> np.ndarray:
        # A diverged actor can output NaN; no NaN may reach the environment or the buffer.
        out = a.astype(np.float64)
        out[~np.isfinite(out).all(axis=-1)] = 0.0
        return out

    # --------------------------------------------------------------------------------------------- learning
    def train_step(self, buffer: ReplayBuffer, gens: torch.Generator | Sequence[torch.Generator]) -> int:
        """All gradient updates due after one environment step; returns the number of update rounds."""
        if self.mixed:
            return self._train_step_mixed(buffer, gens)
        due = self._due()
        rounds = max(due)
        for r in range(rounds):
            batch = buffer.sample(self.batch_max, gens)
            common = batch.head(self.batch_min)
            tds = [g.update(batch.head(g.batch), self._noise(g, g.batch))[:, :self.batch_min] if r < k
                   else g.td(common, self._noise(g, self.batch_min)) for g, k in zip(self.groups, due)]
            self._weight_round(self._rows(tds))
        return rounds

    def _due(self) -> list[int]:
        # Each program's gradient updates due after this env step; a fractional rate keeps its credit.
        due = []
        for g in self.groups:
            g.credit += g.replay_steps
            k = g.credit // g.batch
            g.credit -= k * g.batch
            due.append(k)
        return due

    def _weight_round(self, td: torch.Tensor, rows: np.ndarray | None = None) -> None:
        # One round's TD errors [R, n, batch_min] into the |TD| record and W's Adam step (Eq. 10), of every
        # run or of the listed ``rows`` only.
        if self.any_env_units:
            # The authors' later correction: TD errors in env reward units.
            td = torch.where(self.env_units.reshape(-1, 1, 1), td / self.reward_scale, td)
        self.critic_weights.record(td, rows)
        if self.critic_weights.any_learn:
            self.critic_weights.step(td, rows)  # Eq. 10

    def _train_step_mixed(self, buffer: ReplayBuffer, gens: torch.Generator | Sequence[torch.Generator]) -> int:
        """:meth:`train_step` for a pack across ensembles: each run makes its own number of update rounds.

        Round j of run r is what run r alone does in its round j: it draws its minibatch of its own largest
        batch from its own stream, its programs due update, the rest give TD errors, and its W steps. A run
        whose rounds are done for this step draws nothing and its W does not move; a program whose runs are
        all done is skipped."""
        due = self._due()
        rounds_of = np.array([max(due[k] for k in ks) for ks in self._programs_of])
        rounds = int(rounds_of.max())
        gens = [gens] if isinstance(gens, torch.Generator) else list(gens)
        for j in range(rounds):
            active = rounds_of > j
            batch = buffer.sample_sizes([b if a else 0 for b, a in zip(self.batch_max_runs, active)], gens)
            common = batch.head(self.batch_min)
            tds = []
            for k, (g, n_due) in enumerate(zip(self.groups, due)):
                if j < n_due:  # every run of a program that is due is active
                    tds.append(g.update(self._batch_in(batch.head(g.batch), k))[:, :self.batch_min])
                elif active[self._row_runs_np[k]].any():
                    tds.append(g.td(self._batch_in(common, k)))
                else:
                    tds.append(torch.zeros(g.e * g.runs, self.batch_min, device=self.device))
            # [R, n, batch_min]; the rows of runs that are done are never read
            self._weight_round(self._rows(tds), np.flatnonzero(active))
        return rounds

    def _noise(self, g: DDPGGroup, b: int) -> tuple[torch.Tensor, ...]:
        # The standard-normal draws a TD3/SAC group needs, [E, b, act] each: run r's e members from run r's
        # own stream, so a run's draws do not depend on its pack-mates.
        if not g.noise_draws:
            return ()
        return tuple(torch.cat([torch.randn(g.e, b, self.act_dim, generator=gen) for gen in self.noise_gens])
                     .to(self.device) for _ in range(g.noise_draws))

    def pop_mean_abs_td(self, rows: Sequence[int] | None = None) -> list[list[float]]:
        """Each run's (or the listed runs') mean |TD error| per critic since its last pop, then reset."""
        return self.critic_weights.pop_mean_abs_td(rows)

    # ------------------------------------------------------------------------------------------ checkpoints
    def run_state(self, r: int) -> dict[str, Any]:
        """Run r's whole learning state, member by member in its own order, and its W and noise streams: a
        checkpoint of one run that loads into any pack the run can join (:meth:`load_run_state`)."""
        members = []
        for i in range(self.n):
            k, row = self._member_rows[(r, i)]
            members.append(self.groups[k].row_state(row))
        return {"members": members, "weights": self.critic_weights.row_state(r),
                "noise_gen": self.noise_gens[r].get_state(), "sample_gen": self.sample_gens[r].get_state()}

    def load_run_states(self, states: dict[int, dict[str, Any]]) -> None:
        """Load saved runs' states into their rows (``{run: run_state}``). Every program's update counters are
        shared by its rows, so every run of the pack is loaded, each saved at the same point of training."""
        if sorted(states) != list(range(self.runs)):
            raise ValueError("a pack resumes all its runs from checkpoints, or none")
        shared: dict[int, tuple] = {}
        for r, st in states.items():
            if len(st["members"]) != self.n:
                raise ValueError(f"checkpoint has {len(st['members'])} members, this run has {self.n}")
            for i, ms in enumerate(st["members"]):
                k, row = self._member_rows[(r, i)]
                counters = (ms["n_updates"], ms["credit"], tuple(a["t"] for a in ms["adam"].values()))
                if shared.setdefault(k, counters) != counters:
                    raise ValueError("runs resumed into one pack must come from the same point of training")
                self.groups[k].load_row_state(row, ms)
            self.critic_weights.load_row_state(r, st["weights"])
            self.noise_gens[r].set_state(st["noise_gen"])
            self.sample_gens[r].set_state(st["sample_gen"])
        for g in self.groups:
            g.loaded()


class OneRunEnsemble:
    """One run's ensemble: a pack of one, with single-run shapes (no leading run axis)."""

    def __init__(self, members: list[MemberConfig], obs_dim: int, act_dim: int, action_high: np.ndarray,
                 strategy: str = "softmax_tderror", weight_lr: float = 1e-4,
                 td_units: Literal["scaled", "env"] = "scaled", seed: int = 0,
                 device: torch.device | str = "cpu", layout: Layout = "group",
                 action_low: np.ndarray | None = None, precision: str = "fp32") -> None:
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self.pack = EnsemblePack([members], obs_dim, act_dim, action_high, [strategy], [weight_lr], [td_units],
                                 [seed], device, layout, action_low, precision=precision)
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

    def train_step(self, buffer: ReplayBuffer, gen: torch.Generator) -> int:
        """All gradient updates due after one environment step; returns the number of update rounds."""
        return self.pack.train_step(buffer, gen)

    def _weight_step(self, td: torch.Tensor) -> None:
        self.pack.critic_weights.step(td.unsqueeze(0))

    def pop_mean_abs_td(self) -> list[float]:
        """Mean |TD error| per critic since the last call (NaN before any update), then reset."""
        return self.pack.pop_mean_abs_td()[0]

    def __getattr__(self, name: str) -> Any:
        if name == "pack":
            raise AttributeError(name)
        return getattr(self.pack, name)
