"""Side-by-side speed ratios on this machine: stacked ensemble updates vs a per-member loop, action selection.

Usage: python benchmarks/bench.py [--seconds S]
Prints a table of ratios measured in one run (absolute numbers vary by +-25% on shared machines; the ratios
within one run are what to read). Everything runs on one torch thread.

- peak: float32 matmul GFLOP/s of one thread (2048 x 2048), the limit.
- updates: ensemble gradient updates per second, (a) the looped reference (one nn.Module and one
  torch.optim.Adam per member, as the authors did) vs (b) wqe's stacked groups (R = 1 run per process).
  Useful FLOP per member update = 2 B (4 A + 7 C), A and C the actor's and critic's multiply-adds per sample
  (target actor + target critic forward, critic forward and backward, actor forward and backward through
  the critic).
- select: one ensemble action for 8 members, looped (8 actor calls, 8 critic calls of 8 actions) vs stacked.
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch
from torch import nn

from wqe.rl import presets
from wqe.rl.config import MemberConfig
from wqe.rl.ensemble import Ensemble
from wqe.rl.replay import ReplayBuffer

DIMS = {"pendulum": (3, 1, 3.0), "halfcheetah": (17, 6, 1.0)}


class LoopMember:
    """The authors' structure: separate modules and optimisers per member."""

    def __init__(self, m: MemberConfig, obs: int, act: int, high: float) -> None:
        a = nn.ReLU() if m.activation == "relu" else nn.Softmax(dim=-1)
        self.actor = nn.Sequential(nn.Linear(obs, m.hidden1), a, nn.Linear(m.hidden1, m.hidden2), a,
                                   nn.Linear(m.hidden2, act), nn.Tanh())
        self.c1, self.c2 = nn.Sequential(nn.Linear(obs, m.hidden1), a), nn.Sequential(
            nn.Linear(m.hidden1 + act, m.hidden2), a, nn.Linear(m.hidden2, 1))
        self.high, self.m = high, m
        self.actor_t, self.c1_t, self.c2_t = (copy.deepcopy(x) for x in (self.actor, self.c1, self.c2))
        self.oa = torch.optim.Adam(self.actor.parameters(), lr=m.lr_actor)
        self.oc = torch.optim.Adam(list(self.c1.parameters()) + list(self.c2.parameters()), lr=m.lr_critic)
        self.n = 0

    def q(self, c1, c2, s, a):  # noqa: ANN001, ANN201
        return c2(torch.cat([c1(s), a], -1)).squeeze(-1)

    def update(self, s, a, r, s2, nd) -> None:  # noqa: ANN001
        with torch.no_grad():
            y = r * self.m.reward_scale + self.m.discount * nd * self.q(self.c1_t, self.c2_t, s2, self.actor_t(s2) * self.high)
        loss = (self.q(self.c1, self.c2, s, a) - y).square().mean()
        self.oc.zero_grad()
        loss.backward()
        self.oc.step()
        la = -self.q(self.c1, self.c2, s, self.actor(s) * self.high).mean()
        self.oa.zero_grad()
        la.backward()
        self.oa.step()
        self.n += 1
        if self.n % self.m.interval == 0:
            with torch.no_grad():
                for net, t in ((self.actor, self.actor_t), (self.c1, self.c1_t), (self.c2, self.c2_t)):
                    for p, q in zip(net.parameters(), t.parameters()):
                        q.lerp_(p, self.m.tau)


def macs(m: MemberConfig, obs: int, act: int) -> tuple[int, int]:
    a = obs * m.hidden1 + m.hidden1 * m.hidden2 + m.hidden2 * act
    c = obs * m.hidden1 + (m.hidden1 + act) * m.hidden2 + m.hidden2
    return a, c


def timed(fn, seconds: float) -> float:  # noqa: ANN001
    """Calls per second of fn over about ``seconds`` after a warm-up."""
    for _ in range(3):
        fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def peak_gflops(seconds: float) -> float:
    x, y = torch.randn(2048, 2048), torch.randn(2048, 2048)
    return timed(lambda: x @ y, seconds) * 2 * 2048**3 / 1e9


def buffer(obs: int, act: int) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    b = ReplayBuffer(10_000, obs, act)
    for _ in range(5000):
        b.add(rng.normal(size=obs), rng.uniform(-1, 1, act), rng.normal(), rng.normal(size=obs), False)
    return b


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    peak = peak_gflops(args.seconds)
    print(f"one-thread float32 matmul peak: {peak:.0f} GFLOP/s\n")
    print(f"{'case':<22} {'B':>4} {'loop upd/s':>10} {'wqe upd/s':>10} {'wqe/loop':>8} {'loop %peak':>10} {'wqe %peak':>10}")
    for env, group in (("pendulum", "3good"), ("pendulum", "1good7bad"), ("halfcheetah", "3good")):
        obs, act, high = DIMS[env]
        members = presets.group(env, group)
        bsz = members[0].minibatch
        buf = buffer(obs, act)
        gen = torch.Generator().manual_seed(0)
        loop = [LoopMember(m, obs, act, high) for m in members]

        def loop_round() -> None:
            b = buf.sample(bsz, gen)
            for lm in loop:
                lm.update(b.obs, b.act, b.rew, b.next_obs, b.not_done)

        ens = Ensemble(members, obs, act, np.full(act, high), seed=0)
        for g in ens.groups:  # one update round per call, whatever replay_steps says
            g.replay_steps = g.batch
        r_loop = timed(loop_round, args.seconds)
        r_wqe = timed(lambda: ens.train_step(buf, gen), args.seconds)
        flop = sum(2 * bsz * (4 * a + 7 * c) for a, c in (macs(m, obs, act) for m in members))
        print(f"{env + ' ' + group:<22} {bsz:>4} {r_loop:10.1f} {r_wqe:10.1f} {r_wqe / r_loop:8.2f} "
              f"{100 * r_loop * flop / 1e9 / peak:9.1f}% {100 * r_wqe * flop / 1e9 / peak:9.1f}%")

    members = presets.group("pendulum", "1good7bad")
    loop = [LoopMember(m, 3, 1, 3.0) for m in members]
    ens = Ensemble(members, 3, 1, np.array([3.0]), seed=0)
    obs = np.zeros(3, dtype=np.float32)

    @torch.no_grad()
    def loop_select() -> int:
        s = torch.as_tensor(obs).reshape(1, -1)
        acts = torch.cat([lm.actor(s) * lm.high for lm in loop])
        q = torch.stack([lm.q(lm.c1, lm.c2, s.expand(8, -1), acts) for lm in loop])
        return int(torch.argmax(torch.softmax(q.double(), -1).mean(0)))

    t_loop = 1e6 / timed(loop_select, args.seconds)
    t_wqe = 1e6 / timed(lambda: ens.act(obs), args.seconds)
    print(f"\naction selection, 8 members (pendulum 1good7bad): loop {t_loop:.0f} us, wqe {t_wqe:.0f} us, "
          f"ratio {t_loop / t_wqe:.2f}")


if __name__ == "__main__":
    main()
