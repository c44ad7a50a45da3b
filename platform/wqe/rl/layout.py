"""How the members of a pack become stacked programs: one per architecture and schedule, or zero-padded.

``layout = "group"`` gives every (hidden sizes, activation, minibatch, replay steps) its own program. ``"pad"``
also merges ReLU members of one schedule but different widths, zero-padded to the widest: exact, since a
padded unit's pre-activation is 0 and ReLU passes no gradient at 0, so padded weights get zero gradients and
stay zero under Adam and the soft update.
"""

from __future__ import annotations

from typing import Literal

import torch

from wqe.rl.networks import Params

Layout = Literal["group", "pad"]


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


def _pad_actor(p: Params, h1: int, h2: int, obs: int, act: int, w1: int, w2: int) -> Params:
    return [*_pad_layer(p[0], p[1], [(0, obs, 0)], obs, h1, w1), *_pad_layer(p[2], p[3], [(0, h1, 0)], w1, h2, w2),
            *_pad_layer(p[4], p[5], [(0, h2, 0)], w2, act, act)]


def _pad_critic(p: Params, h1: int, h2: int, obs: int, act: int, w1: int, w2: int) -> Params:
    # The second layer's input is [h1 units, action]: the action rows move behind the padded units.
    return [*_pad_layer(p[0], p[1], [(0, obs, 0)], obs, h1, w1),
            *_pad_layer(p[2], p[3], [(0, h1, 0), (h1, act, w1)], w1 + act, h2, w2),
            *_pad_layer(p[4], p[5], [(0, h2, 0)], w2, 1, 1)]
