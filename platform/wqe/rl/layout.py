"""How the members of a pack become stacked programs: one per architecture and schedule, or zero-padded.

``layout = "group"`` gives every member shape (:class:`ShapeKey`: hidden sizes, activation, minibatch, replay
steps, learner) its own program. ``"pad"`` also merges DDPG ReLU members of one schedule but different widths,
zero-padded to the widest: exact, since a padded unit's pre-activation is 0 and ReLU passes no gradient at 0,
so padded weights get zero gradients and stay zero under Adam and the soft update.

A pack whose runs share one ensemble's shapes stacks ``R x e`` members per program, run-major
(:func:`stacked_programs`); a pack across ensembles (DDPG only) stacks, per shape, whichever members of
whichever runs have it (:func:`mixed_programs`). Either way a :class:`Program` lists the (run, member) of each
of its rows, and the ensemble turns it into a learner group (``wqe/rl/ensemble.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple, Sequence

import torch

from wqe.rl.config import MemberConfig
from wqe.rl.networks import Params, init_actor, init_critic

__all__ = ["Layout", "ShapeKey", "shape_key", "Nets", "init_networks", "Program", "stacked_programs",
           "mixed_programs", "pad_actor", "pad_critic"]

Layout = Literal["group", "pad"]
#: One stack's networks: actor, critic, and a TD3/SAC member's second critic.
Nets = tuple[Params, ...]


class ShapeKey(NamedTuple):
    """What must agree for members to share one stacked program: architecture, update schedule and learner
    (a TD3 member's actor delay is part of its schedule)."""

    hidden1: int
    hidden2: int
    activation: str
    minibatch: int
    replay_steps: int
    algo: str
    policy_delay: int  # 0 unless TD3


def shape_key(m: MemberConfig) -> ShapeKey:
    """The :class:`ShapeKey` of member ``m``."""
    return ShapeKey(*m.architecture, m.minibatch, m.replay_steps, m.algo, m.policy_delay if m.algo == "td3" else 0)


@dataclass
class Program:
    """One stacked program to build: its rows' (run, member) and configs in row order, the members' positions
    in a run (``indices``), the number of stacked runs, and the stacked networks."""

    rows: list[tuple[int, int]]
    configs: list[MemberConfig]
    indices: list[int]
    runs: int
    nets: Nets


def init_networks(members: Sequence[MemberConfig], seed: int, obs_dim: int, act_dim: int) -> dict[ShapeKey, Nets]:
    """One run's networks, per exact shape in order of first appearance (the same for every layout and whatever
    pack the run is in): its initialisation stream is consumed in this order."""
    exact: dict[ShapeKey, list[int]] = {}
    for i, m in enumerate(members):
        exact.setdefault(shape_key(m), []).append(i)
    gen = torch.Generator().manual_seed(int(seed))
    nets: dict[ShapeKey, Nets] = {}
    for key, idx in exact.items():
        m0 = members[idx[0]]
        h1, h2, _ = m0.architecture
        out = 2 * act_dim if m0.algo == "sac" else act_dim  # SAC's actor gives mean and log std
        nets[key] = (init_actor(len(idx), obs_dim, out, h1, h2, gen),
                     init_critic(len(idx), obs_dim, act_dim, h1, h2, gen))
        if m0.twin:
            nets[key] += (init_critic(len(idx), obs_dim, act_dim, h1, h2, gen),)
    return nets


def _stack(parts: list[Params]) -> Params:
    return [torch.cat(layer) for layer in zip(*parts)]


def stacked_programs(members: Sequence[Sequence[MemberConfig]], inits: Sequence[dict[ShapeKey, Nets]],
                     layout: Layout, obs_dim: int, act_dim: int) -> list[Program]:
    """Programs of a pack whose runs share one ensemble's shapes: ``R x e`` members each, run-major."""
    runs, shapes = len(members), [shape_key(m) for m in members[0]]
    exact: dict[ShapeKey, list[int]] = {}
    for i, key in enumerate(shapes):
        exact.setdefault(key, []).append(i)
    subgroups = list(exact.values())
    params = [[nets[shapes[idx[0]]] for idx in subgroups] for nets in inits]  # [run][subgroup]
    merged: dict[tuple, list[int]] = {}  # program key -> subgroup numbers
    for k, idx in enumerate(subgroups):
        s = shapes[idx[0]]
        pad = layout == "pad" and s.activation == "relu" and s.algo == "ddpg"  # only DDPG members are padded
        merged.setdefault(("relu", s.minibatch, s.replay_steps) if pad else s, []).append(k)
    programs = []
    for ks in merged.values():
        indices = [i for k in ks for i in subgroups[k]]
        w1 = max(shapes[subgroups[k][0]].hidden1 for k in ks)
        w2 = max(shapes[subgroups[k][0]].hidden2 for k in ks)
        actor, critic, critic2 = [], [], []
        for r in range(runs):
            for k in ks:
                h1, h2 = shapes[subgroups[k][0]][:2]
                a, c, *c2 = params[r][k]
                if len(ks) > 1:
                    a = pad_actor(a, h1, h2, obs_dim, act_dim, w1, w2)
                    c = pad_critic(c, h1, h2, obs_dim, act_dim, w1, w2)
                actor.append(a)
                critic.append(c)
                critic2 += c2
        rows = [(r, i) for r in range(runs) for i in indices]
        twin = (_stack(critic2),) if critic2 else ()
        programs.append(Program(rows, [members[r][i] for r, i in rows], indices, runs,
                                (_stack(actor), _stack(critic), *twin)))
    return programs


def mixed_programs(members: Sequence[Sequence[MemberConfig]],
                   inits: Sequence[dict[ShapeKey, Nets]]) -> list[Program]:
    """Programs of a pack across ensembles (DDPG members): one per shape, holding every (run, member) of it.

    A program's rows belong to different runs in different numbers, so it runs as a stack of single-member
    "runs" (``runs = rows, indices = [0]``) whose inputs the pack gathers per row; every member is still its
    own matrix, so a run's numbers do not depend on its pack-mates."""
    rows: dict[ShapeKey, list[tuple[int, int]]] = {}
    for r, ms in enumerate(members):
        for i, m in enumerate(ms):
            rows.setdefault(shape_key(m), []).append((r, i))
    programs = []
    for key, rs in rows.items():
        # Each run's members of this shape, in its own order: its initialised stack for this shape.
        parts = [inits[r][key] for r in dict.fromkeys(r for r, _ in rs)]
        nets = _stack([p[0] for p in parts]), _stack([p[1] for p in parts])
        programs.append(Program(rs, [members[r][i] for r, i in rs], [0], len(rs), nets))
    return programs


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


def pad_actor(p: Params, h1: int, h2: int, obs: int, act: int, w1: int, w2: int) -> Params:
    """Stacked actors of hidden sizes ``h1, h2`` zero-padded to ``w1, w2``."""
    return [*_pad_layer(p[0], p[1], [(0, obs, 0)], obs, h1, w1), *_pad_layer(p[2], p[3], [(0, h1, 0)], w1, h2, w2),
            *_pad_layer(p[4], p[5], [(0, h2, 0)], w2, act, act)]


def pad_critic(p: Params, h1: int, h2: int, obs: int, act: int, w1: int, w2: int) -> Params:
    """Stacked critics of hidden sizes ``h1, h2`` zero-padded to ``w1, w2``."""
    # The second layer's input is [h1 units, action]: the action rows move behind the padded units.
    return [*_pad_layer(p[0], p[1], [(0, obs, 0)], obs, h1, w1),
            *_pad_layer(p[2], p[3], [(0, h1, 0), (h1, act, w1)], w1 + act, h2, w2),
            *_pad_layer(p[4], p[5], [(0, h2, 0)], w2, 1, 1)]
