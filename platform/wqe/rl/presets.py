"""The paper's member groups (Section 4) and the Table 1 search space, as data.

Members are written in the authors' notation: ``lr_actor/lr_critic activation L1-L2 i<interval> g<discount>
rs<reward scale>``. They come from the agent YAMLs of ``renata-garcia/wce_ddpg@9b8fbdf``
(``cfg/agent_{pd,cp,hc}_{3good,1good_1bad,1good_2bad,1good_7bad}_j0.yaml``; docs/upstream-code.md lists them
with permalinks). Member 0 of every ``1good*`` group is the good one, and the ``best_single`` baseline is that
good member alone.

``1good3bad`` (the paper's) is not public. We reconstruct it per env as the public ``1good2bad`` plus the
first bad member of ``1good7bad`` (in the authors' order) that ``1good2bad`` lacks. In every env the public
``1good2bad`` bad members are the last two of ``1good7bad`` and the ``1good1bad`` bad member is one of them,
so the groups nest: 1good1bad < 1good2bad < 1good3bad < 1good7bad. Swimmer has no public configs at all; it
is studied with random ensembles only.
"""

from __future__ import annotations

from typing import Any

from wqe.rl.config import MemberConfig

#: replay_steps / minibatch per environment, shared by every member of that env's presets.
ENV_REPLAY: dict[str, tuple[int, int]] = {
    "pendulum": (64, 16),
    "cartpole": (128, 64),
    "halfcheetah": (256, 128),
}

_GROUPS: dict[str, dict[str, list[str]]] = {
    "pendulum": {
        "3good": ["1e-4/1e-3 relu 400-300 i10 g0.99 rs0.1",
                  "1e-4/1e-3 relu 400-300 i100 g0.99 rs0.1",
                  "1e-4/1e-4 relu 300-200 i100 g0.99 rs0.01"],
        "bad7": ["1e-4/1e-3 softmax 400-300 i100 g0.99 rs0.01",
                 "1e-3/1e-3 softmax 100-50 i100 g0.99 rs1",
                 "1e-4/1e-4 softmax 100-50 i10 g0.99 rs1",
                 "1e-4/1e-3 softmax 400-300 i100 g0.98 rs1",
                 "1e-4/1e-3 softmax 400-300 i100 g0.99 rs1",
                 "1e-4/1e-3 softmax 100-50 i100 g0.99 rs1",
                 "1e-4/1e-3 softmax 100-50 i10 g0.99 rs1"],
        "bad1": ["1e-4/1e-3 softmax 100-50 i10 g0.99 rs1"],
    },
    "cartpole": {
        "3good": ["1e-4/1e-3 relu 400-300 i100 g0.99 rs0.01",
                  "1e-3/1e-3 relu 300-200 i10 g0.99 rs0.01",
                  "1e-4/1e-3 relu 400-300 i100 g0.99 rs0.1"],
        "bad7": ["1e-4/1e-3 softmax 400-300 i100 g0.98 rs1",
                 "1e-4/1e-3 softmax 400-300 i100 g0.99 rs1",
                 "1e-4/1e-4 softmax 100-50 i10 g0.99 rs1",
                 "1e-4/1e-3 softmax 100-50 i10 g0.99 rs1",
                 "1e-4/1e-3 softmax 100-50 i100 g0.99 rs1",
                 "1e-3/1e-4 softmax 100-50 i10 g0.99 rs1",
                 "1e-3/1e-3 softmax 100-50 i100 g0.99 rs1"],
        "bad1": ["1e-3/1e-3 softmax 100-50 i100 g0.99 rs1"],
    },
    "halfcheetah": {
        "3good": ["1e-4/1e-4 relu 400-200 i1000 g0.99 rs0.1",
                  "1e-4/1e-4 relu 300-300 i100 g0.99 rs0.01",
                  "1e-4/1e-4 relu 300-200 i1000 g0.99 rs0.01"],
        "bad7": ["1e-3/1e-3 relu 300-200 i100 g0.99 rs0.01",
                 "1e-4/1e-3 softmax 400-300 i1000 g0.98 rs0.1",
                 "1e-4/1e-3 softmax 400-300 i1000 g0.99 rs0.01",
                 "1e-4/1e-3 softmax 100-50 i1000 g0.99 rs0.01",
                 "1e-4/1e-3 softmax 400-300 i1000 g0.98 rs0.01",
                 "1e-4/1e-4 softmax 100-50 i100 g0.99 rs1",
                 "1e-3/1e-4 softmax 100-50 i100 g0.99 rs1"],
        "bad1": ["1e-3/1e-4 softmax 100-50 i100 g0.99 rs1"],
    },
}

GROUP_NAMES: tuple[str, ...] = ("3good", "1good1bad", "1good2bad", "1good3bad", "1good7bad", "best_single", "mixed")

#: Groups for any task, including one without presets (docs/method.md, "Presets"):
#: - ``modern``: DDPG as today's libraries set it (a soft target update with tau 0.005 after every gradient
#:   update, one update per step, 256-256 ReLU layers, exploration noise 0.2 of the action half-range) at the
#:   three learning rates in common use: SB3's 1e-3, CleanRL's 3e-4, and the DDPG paper's 1e-4 / 1e-3;
#: - ``random``: members drawn from Table 1 with a seed (the paper's premise: no tuning at all; drawn by
#:   ``wqe.study.sampling``);
#: - ``paper-good``: the settings the authors tuned for the paper's tasks, one per task (member 0 of its 3good
#:   group, with that task's update schedule and the paper's noise), a transfer guess.
GENERIC_GROUPS: tuple[str, ...] = ("modern", "random", "paper-good")
#: Members of a ``random`` group unless asked otherwise (the paper's groups have 3 to 8).
RANDOM_SIZE = 4

#: Envs that use another env's preset members: the corrected cart-pole is the same task with other physics.
PRESETS_OF: dict[str, str] = {"cartpole-corrected": "cartpole"}


def _bad_members(g: dict[str, list[str]], name: str) -> list[str]:
    """The bad members of a ``1good*bad`` group, in the authors' order."""
    bad7 = g["bad7"]
    bad2 = bad7[5:7]  # the public 1good_2bad: the last two of 1good_7bad, in its order (checked by a test)
    if name == "1good1bad":
        return g["bad1"]
    if name == "1good2bad":
        return bad2
    if name == "1good3bad":  # reconstruction: 1good_2bad + the first 1good_7bad member it lacks
        return bad2 + [next(m for m in bad7 if m not in bad2)]
    return bad7


def parse_member(text: str, replay_steps: int, minibatch: int, extra_label: str = "", **extra: Any) -> MemberConfig:
    """Parse ``"1e-4/1e-3 relu 400-300 i10 g0.99 rs0.1"`` into a MemberConfig (``extra_label`` prefixes its label)."""
    lrs, act, layers, interval, gamma, rs = text.split()
    lr_a, lr_c = (float(x) for x in lrs.split("/"))
    h1, h2 = (int(x) for x in layers.split("-"))
    return MemberConfig(lr_actor=lr_a, lr_critic=lr_c, activation=act, hidden1=h1, hidden2=h2,
                        interval=int(interval[1:]), discount=float(gamma[1:]), reward_scale=float(rs[2:]),
                        replay_steps=replay_steps, minibatch=minibatch,
                        label=f"{extra_label}: {text}" if extra_label else text, **extra)


def preset_envs() -> tuple[str, ...]:
    """Environment keys that have preset groups."""
    return tuple(_GROUPS) + tuple(PRESETS_OF)


def modern(action_half_range: float = 1.0) -> list[MemberConfig]:
    """The ``modern`` group; its OU sigma is 0.2 of the task's (mean) action half-range."""
    base = dict(hidden1=256, hidden2=256, tau=0.005, interval=1, replay_steps=64, minibatch=64, reward_scale=0.1,
                ou_sigma=0.2 * float(action_half_range))
    return [MemberConfig(**base, lr_actor=a, lr_critic=c, label=f"modern {name}")
            for name, a, c in (("sb3 1e-3", 1e-3, 1e-3), ("cleanrl 3e-4", 3e-4, 3e-4), ("ddpg 1e-4/1e-3", 1e-4, 1e-3))]


def paper_good() -> list[MemberConfig]:
    """The ``paper-good`` group: each paper task's good member, with its task's replay_steps / minibatch."""
    return [parse_member(g["3good"][0], *ENV_REPLAY[env_key], extra_label=env_key)
            for env_key, g in _GROUPS.items()]


def group(env_key: str, name: str, action_half_range: float = 1.0) -> list[MemberConfig]:
    """The members of preset group ``name`` (GROUP_NAMES, or the generic ``modern`` and ``paper-good``) for env
    ``env_key``; ``action_half_range`` scales the noise of ``modern``'s members (DDPG, in action units)."""
    if name == "paper-good":
        return paper_good()
    if name == "modern":
        return modern(action_half_range)
    env_key = PRESETS_OF.get(env_key, env_key)
    if env_key not in _GROUPS:
        raise ValueError(f"no preset groups for env {env_key!r} (presets exist for {', '.join(preset_envs())}): "
                         f"use a generic group ({', '.join(GENERIC_GROUPS)}) or your own members")
    if name not in GROUP_NAMES:
        raise ValueError(f"unknown group {name!r}: choose one of {', '.join(GROUP_NAMES)}")
    g = _GROUPS[env_key]
    replay, batch = ENV_REPLAY[env_key]
    good = g["3good"][0]
    if name == "3good":
        return [parse_member(t, replay, batch, role="good") for t in g["3good"]]
    if name == "best_single":
        return [parse_member(good, replay, batch, role="good")]
    if name == "mixed":  # the paper's future work: 1good1bad's two DDPG members, plus a TD3 and a SAC member
        return [parse_member(good, replay, batch, role="good"), parse_member(g["bad1"][0], replay, batch, role="bad"),
                # their defaults explore with Gaussian 0.1 of the action half-range (ALGO_DEFAULTS), as CleanRL
                # scales TD3's exploration noise: the trainer scales it by the task's box, so nothing here does
                MemberConfig(algo="td3", label="td3 (its paper's defaults)"),
                MemberConfig(algo="sac", label="sac (its paper's defaults)")]
    bads = _bad_members(g, name)
    return [parse_member(good, replay, batch, role="good")] + [parse_member(t, replay, batch, role="bad") for t in bads]


#: Paper Table 1 as data: each hyperparameter's allowed values. Constants have a single value.
#: "learning_rate" is one entry in the paper; random ensembles draw lr_actor and lr_critic from it separately,
#: as the authors' configs set them separately.
SEARCH_SPACE: dict[str, tuple[Any, ...]] = {
    "discount": (0.99,),
    "reward_scale": (0.01,),
    "tau": (0.01,),
    "interval": (10, 100),
    "lr_actor": (1e-3, 1e-4),
    "lr_critic": (1e-3, 1e-4),
    "replay_steps": (64, 128, 256),
    "minibatch": (16, 64, 128),
    "hidden1": (50, 100, 200, 300, 400),
    "hidden2": (50, 100, 200, 300, 400),
    "activation": ("relu", "softmax"),
    "memory_size": (1_000_000,),
    "observation_steps": (1000,),
}
