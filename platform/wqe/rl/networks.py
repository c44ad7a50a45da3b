"""Stacked actor and critic networks: E members of one architecture as one batched tensor program.

Every weight has a leading member dimension: a layer is ``W [E, in, out]`` and ``b [E, 1, out]``, applied with
``baddbmm``. Members of R runs fold into E (run-major), so nothing here assumes that E is one ensemble; an
input can be one per member or one per run, shared by the run's members.

Layouts, as the authors built them (docs/upstream-code.md, "DDPG members"):
- actor: ``L1 -> L2 -> center + scale * tanh`` onto the action box (``scale = high`` for a symmetric one);
- critic: ``L1(s)``, then the action concatenated, ``-> L2 -> linear``.
Initialisation is Keras' default, which the authors used: Glorot-uniform kernels, zero biases.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import torch

Params = list[torch.Tensor]
Activation = Callable[[torch.Tensor], torch.Tensor]


def activation(name: str) -> Activation:
    """The hidden activation: ``relu`` or a real softmax over the layer's units (as Keras' ``softmax``)."""
    if name == "relu":
        return torch.relu
    if name == "softmax":
        return lambda x: torch.softmax(x, dim=-1)
    raise ValueError(f"unknown activation {name!r}: choose relu or softmax")


def glorot_layer(e: int, fan_in: int, fan_out: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """A stacked dense layer with Glorot-uniform kernels ``[e, fan_in, fan_out]`` and zero biases ``[e, 1, fan_out]``."""
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    w = (torch.rand(e, fan_in, fan_out, generator=gen, dtype=torch.float32) * 2 - 1) * limit
    return w, torch.zeros(e, 1, fan_out)


def init_actor(e: int, obs_dim: int, act_dim: int, h1: int, h2: int, gen: torch.Generator) -> Params:
    """Parameters [W1, b1, W2, b2, W3, b3] of e stacked actors."""
    return [*glorot_layer(e, obs_dim, h1, gen), *glorot_layer(e, h1, h2, gen), *glorot_layer(e, h2, act_dim, gen)]


def init_critic(e: int, obs_dim: int, act_dim: int, h1: int, h2: int, gen: torch.Generator) -> Params:
    """Parameters [W1, b1, W2, b2, W3, b3] of e stacked critics; W2 takes [h1 units, action]."""
    return [*glorot_layer(e, obs_dim, h1, gen), *glorot_layer(e, h1 + act_dim, h2, gen), *glorot_layer(e, h2, 1, gen)]


def dense(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, shared: bool = False) -> torch.Tensor:
    """x @ w + b per member, ``[E, B, out]``.

    ``x`` is ``[E, B, in]``, one input per member, or with ``shared`` ``[R, B, in]``: one input per run, shared
    by that run's ``E / R`` members (members are stored run-major: member k of run r is row ``r * E/R + k``).
    """
    if shared:
        x = per_member(x, w.shape[0] // x.shape[0])
    return bmm_add(b, x, w)


def bmm_add(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``b + x @ w`` per member (``torch.baddbmm``), rounding the same however many members are stacked.

    A stack of one member whose product has a dimension of 1 (a critic's output layer, a one-dimensional
    action or observation) takes BLAS's matrix-vector path, forward or backward, which rounds differently
    from the batched kernel of every larger stack (measured for most batch sizes). Such a stack runs as two,
    with a stride-0 copy whose results are discarded, so a run's numbers never depend on how many members
    share its program (a one-member group alone and the same member in a pack).
    """
    if x.dtype != w.dtype:  # mixed precision: the product runs in the kernel's dtype (see Precision)
        x = x.to(w.dtype)
    if b.dtype != w.dtype:
        b = b.to(w.dtype)
    if w.shape[0] == 1 and 1 in w.shape[1:]:
        two = lambda t: t.expand(2, *t.shape[1:])  # noqa: E731
        return torch.baddbmm(two(b), two(x), two(w))[:1]
    return torch.baddbmm(b, x, w)


def per_member(x: torch.Tensor, e: int) -> torch.Tensor:
    """Repeat a per-run tensor ``[R, ...]`` for each of the run's ``e`` members: ``[R * e, ...]`` run-major."""
    if e == 1:
        return x
    if x.shape[0] == 1:
        return x.expand(e, *x.shape[1:])  # one run: a view, no copy
    return x.unsqueeze(1).expand(x.shape[0], e, *x.shape[1:]).reshape(x.shape[0] * e, *x.shape[1:])


def actor_forward(p: Params, s: torch.Tensor, act: Activation, action_scale: torch.Tensor,
                  shared: bool = False, action_center: torch.Tensor | None = None) -> torch.Tensor:
    """mu(s) for every member: ``[E, B, act_dim]``; ``shared``: ``s`` is per run (see :func:`dense`).

    The tanh output maps onto the action box: ``center + scale * tanh``, with ``scale = (high - low) / 2``
    and ``center = (high + low) / 2`` (None for a symmetric box, the paper's tasks)."""
    h = act(dense(s, p[0], p[1], shared))
    h = act(dense(h, p[2], p[3]))
    a = torch.tanh(dense(h, p[4], p[5])) * action_scale
    return a if action_center is None else a + action_center


def critic_forward(p: Params, s: torch.Tensor, a: torch.Tensor, act: Activation, shared_s: bool = False,
                   shared_a: bool = False) -> torch.Tensor:
    """Q(s, a) for every member: ``[E, B]``. ``s`` and ``a`` are per member, or per run where flagged shared."""
    h = act(dense(s, p[0], p[1], shared_s))
    if shared_a:
        a = per_member(a, h.shape[0] // a.shape[0])
    h = act(dense(torch.cat([h, a.to(h.dtype)], dim=-1), p[2], p[3]))
    return dense(h, p[4], p[5]).squeeze(-1)


def split_w2(p: Params, h1: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The critic's second-layer kernel as (state rows ``[E, h1, h2]``, action rows ``[E, act, h2]``) views."""
    return p[2][:, :h1], p[2][:, h1:]


def critic_of_actions(p: Params, s: torch.Tensor, a: torch.Tensor, act: Activation,
                      w2: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Q(s, a) for every member, ``[E, B]``, for a gradient with respect to the actions ``a [E, B, act]`` only
    (the DDPG actor step through a frozen critic); ``s`` is per run ``[R, B, obs]``.

    The same function as :func:`critic_forward`, with the second layer split into its state rows and its
    action rows, so the backward pass computes ``dZ @ W2[h1:]^T`` (act columns) instead of the gradient of
    the whole concatenated input (h1 + act columns), which is one of an update's dozen large products wasted.
    """
    h = act(dense(s, p[0], p[1], shared=True))
    w_s, w_a = w2 or split_w2(p, h.shape[-1])
    z = bmm_add(bmm_add(p[3], h, w_s), a, w_a)
    return dense(act(z), p[4], p[5]).squeeze(-1)


def critic_scores(p: Params, s: torch.Tensor, a: torch.Tensor, act: Activation,
                  w2: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Q(s_r, a_j) for every member and every candidate action of its run, ``[E, N]``: ``s`` is ``[R, 1, obs]``
    (one state per run), ``a`` is ``[R, N, act]``.

    The same function as :func:`critic_forward`, computed the cheap way: the state part of the second layer,
    ``h1(s) @ W2[:h1]``, is the same for all N actions, so it is one row per member instead of N (N = n
    members at every acting step), and only the action part ``a @ W2[h1:]`` has N rows.
    """
    h = act(dense(s, p[0], p[1], shared=True))  # [E, 1, h1]
    w_s, w_a = w2 or split_w2(p, h.shape[-1])
    z = bmm_add(bmm_add(p[3], h, w_s), per_member(a, p[2].shape[0] // a.shape[0]), w_a)
    return dense(act(z), p[4], p[5]).squeeze(-1)


#: The matrix-product precisions a run can choose (``TrainConfig.precision``).
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}
#: Which entries of a network's parameter list [W1, b1, W2, b2, W3, b3] are multiplied in low precision: the
#: hidden layers' kernels. The output layer (a critic's Q, an actor's pre-tanh action) stays fp32.
LOW_PRECISION_KERNELS = (0, 2)


class _Stored(torch.autograd.Function):
    """Forward: the stored low-precision copy of a master weight. Backward: the gradient, in fp32, to the master."""

    @staticmethod
    def forward(ctx, master: torch.Tensor, copy: torch.Tensor) -> torch.Tensor:  # noqa: ANN001
        return copy.view_as(copy)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:  # noqa: ANN001
        return grad.to(torch.float32), None


class Precision:
    """Mixed precision for a group's networks: fp32 master weights, matrix products in ``fp32`` or ``bf16``.

    With ``bf16`` every tracked network keeps bfloat16 copies of its hidden kernels (W1, W2), which the matrix
    products read; they are refreshed in place (one cast) after each change of the master weights: an Adam
    step, a soft target update. Casting inside every forward pass instead would cost a cast per use, and a
    cast moves as many bytes as the bf16 product saves at the paper's batch sizes (``benchmarks/README.md``).
    Adam's moments, the soft update, biases, the output layers, Q values, TD targets and errors, and W stay
    fp32 (or float64). With ``fp32`` this class hands out the parameters themselves: nothing changes.
    """

    def __init__(self, name: str = "fp32") -> None:
        if name not in PRECISIONS:
            raise ValueError(f"unknown precision {name!r}: choose {' or '.join(PRECISIONS)}")
        self.name, self.dtype = name, PRECISIONS[name]
        self.low = self.dtype != torch.float32
        self._masters: dict[str, Params] = {}
        self._copies: dict[str, list[torch.Tensor | None]] = {}
        self._const: dict[str, Params] = {}

    def track(self, nets: dict[str, Params]) -> None:
        """Register networks by name (their parameter lists; the tensors are updated in place later)."""
        for name, ps in nets.items():
            self._masters[name] = ps
            copies = [p.detach().to(self.dtype) if self.low and i in LOW_PRECISION_KERNELS else None
                      for i, p in enumerate(ps)]
            self._copies[name] = copies
            self._const[name] = [p.detach() if c is None else c for p, c in zip(ps, copies)]

    def grad(self, name: str) -> Params:
        """The network's weights for a forward pass whose gradient reaches the fp32 masters."""
        if not self.low:
            return self._masters[name]
        return [p if c is None else _Stored.apply(p, c) for p, c in zip(self._masters[name], self._copies[name])]

    def const(self, name: str) -> Params:
        """The network's weights for a forward pass without gradient to them (targets, a frozen critic)."""
        return self._const[name]

    def refresh_all(self) -> None:
        """Refresh every tracked network's copies (after its masters were loaded from a checkpoint)."""
        self.refresh(*self._masters)

    @torch.no_grad()
    def refresh(self, *names: str) -> None:
        """Copy the named masters into their low-precision copies (after the masters changed)."""
        if self.low:
            for name in names:
                for p, c in zip(self._masters[name], self._copies[name]):
                    if c is not None:
                        c.copy_(p)


class BatchedAdam:
    """Adam over stacked parameters with one learning rate per member.

    The update is torch.optim.Adam's (bias-corrected moments, eps added to the corrected root), so a stacked
    group of E members steps exactly like E separate Adams. It runs as torch's fused Adam kernel, one pass
    over parameter, gradient and moments, once per distinct learning rate over that rate's members: the
    separate foreach passes read and wrote every moment about 20 times per step, which made Adam the largest
    memory traffic of an update (``benchmarks/README.md``). Each member is its own tensor in the kernel's list
    (a view), so its arithmetic is the same whichever other members share the stack.
    """

    def __init__(self, params: Params, lr: torch.Tensor, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params = params
        self.b1, self.b2 = betas
        self.eps = eps
        self.t = 0
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.step_t = torch.zeros((), dtype=torch.float32, device=params[0].device)
        self.by_lr: dict[float, list[int]] = {}
        for i, x in enumerate(lr.reshape(-1).tolist()):
            self.by_lr.setdefault(x, []).append(i)
        members = [[t.unbind(0) for t in ts] for ts in ([p.detach() for p in params], self.m, self.v)]
        self._views = {x: [[per[i] for per in ts for i in idx] for ts in members] for x, idx in self.by_lr.items()}

    @torch.no_grad()
    def step(self, grads: Params) -> None:
        """One Adam step of every member with the given gradients."""
        self.t += 1
        self.step_t.fill_(self.t)
        split = [g.unbind(0) for g in grads]
        for x, idx in self.by_lr.items():
            ps, ms, vs = self._views[x]
            gs = [per[i] for per in split for i in idx]
            torch._fused_adam_(ps, gs, ms, vs, [], [self.step_t] * len(ps), lr=x, beta1=self.b1, beta2=self.b2,
                               weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)

    def row_state(self, row: int) -> dict[str, Any]:
        """One member's Adam state (its moments, the shared step count), for a checkpoint."""
        return {"t": self.t, "m": [m[row].clone() for m in self.m], "v": [v[row].clone() for v in self.v]}

    @torch.no_grad()
    def load_row_state(self, row: int, state: dict[str, Any]) -> None:
        """Put one member's saved Adam state back (in place: the fused kernel's views stay valid)."""
        for dst, src in zip(self.m + self.v, state["m"] + state["v"]):
            dst[row].copy_(src)
        self.t = int(state["t"])
