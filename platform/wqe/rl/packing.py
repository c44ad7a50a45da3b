"""Which runs may train together in one lockstep pack (:func:`pack_key`): the queue forms packs by it and the
trainer refuses a pack whose runs disagree."""

from __future__ import annotations

from typing import NamedTuple, Sequence

from wqe.envs import resolve_env
from wqe.rl.config import PER_RUN_FIELDS, MemberConfig, TrainConfig
from wqe.rl.ensemble import ShapeKey, shape_key

__all__ = ["PackKey", "pack_key"]


class PackKey(NamedTuple):
    """What runs must share to train in one lockstep pack (:func:`pack_key`); equal keys pack together."""

    shared: str  # the run config outside PER_RUN_FIELDS, the env as its id (a repr of its sorted items)
    observation_steps: int  # the largest over members
    memory_size: int  # the largest over members
    shapes: tuple[ShapeKey, ...] | None  # the member shapes position by position; None for DDPG members
    algo: str | None  # the members' one algorithm, None if they mix; "ddpg": runs of other ensembles may join
    members: int
    minibatch: int  # the smallest over members


def pack_key(config: TrainConfig, members: Sequence[MemberConfig]) -> PackKey:
    """What runs must share to train in one lockstep pack: the run config outside
    :data:`~wqe.rl.config.PER_RUN_FIELDS` (task, length, test schedule, precision), the observation phase and
    the replay capacity; and either the member shapes position by position (runs of one ensemble), or, for
    DDPG members, only the number of members and the smallest minibatch: DDPG runs of different ensembles
    pack together (``EnsemblePack`` stacks each shape across them).

    Seeds, aggregation, mode, W settings and every member hyperparameter that is not a shape may differ.
    """
    shared = {k: v for k, v in config.model_dump().items() if k not in PER_RUN_FIELDS}
    shared["env"] = resolve_env(config.env, config.env_modules).env_id  # an alias and its id are one task
    algos = {m.algo for m in members}
    # The shapes decide the algorithm, member count and minibatch of a non-DDPG key, so these fields make no
    # two keys of different shapes equal; ``key[-3] == "ddpg"`` still tells a DDPG key (study/queue.py).
    shapes = None if algos == {"ddpg"} else tuple(shape_key(m) for m in members)
    return PackKey(repr(sorted(shared.items())), max(m.observation_steps for m in members),
                   max(m.memory_size for m in members), shapes, algos.pop() if len(algos) == 1 else None,
                   len(members), min(m.minibatch for m in members))
