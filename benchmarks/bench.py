"""The performance benchmark table, measured side by side in one run on one torch thread (a worker process's setup).

Usage: python benchmarks/bench.py [--seconds S] [--no-sb3] [--no-compile] [--runs 1,8,30] [--precision fp32,bf16]

Prints, in one run (absolute numbers vary by +-25% on shared machines; read the ratios):
- peak: float32 matmul GFLOP/s of one thread (2048 x 2048), the limit;
- training: env steps per second per run, the speed-up in run-steps per second over the looped reference,
  and useful FLOP/s as a fraction of the peak, for (a) the looped reference (one nn.Module and one
  torch.optim.Adam per member, a Python loop, as the authors did), (b) wqe with R = 1, (c) R = 8 and
  (d) R = 30 runs in lockstep in one process, in each ``--precision`` (bf16 rows also give their ratio to
  fp32 at the same R); each measured in the training phase of the real loop (action
  selection, OU noise, env step, replay insert, every gradient update the schedule asks for, W step);
- layouts: members of different widths as separate stacked groups vs zero-padded into one (R = 8);
- action selection latency for 8 members: looped vs batched, and per run inside a pack of 8;
- torch.compile of the stacked forward passes (compile time and ratio), unless --no-compile;
- Stable-Baselines3 DDPG with the good member's hyperparameters on the same env, unless --no-sb3 (it is
  installed into benchmarks/.venv-sb3, never into the project's environment).

Useful FLOP per member update = 2 B (4 A + 7 C), A and C the actor's and critic's multiply-adds per sample
(target actor + target critic forward, critic forward and backward, actor forward and backward through the
critic); padding and action selection are not counted as useful.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from wqe import aggregation
from wqe.envs import resolve_env
from wqe.envs.vector import final_observations, make_vector
from wqe.rl import presets
from wqe.rl.config import MemberConfig
from wqe.rl.ensemble import EnsemblePack
from wqe.rl.hardware import machine_description
from wqe.rl.reference import ReferenceEnsemble
from wqe.rl.replay import OUNoise, ReplayBuffer
from wqe.study.sampling import sample_ensembles

HERE = Path(__file__).resolve().parent
FILL = 2000  # random transitions in the buffer before timing (the observation phase)


def case_members(env: str, group: str) -> list[MemberConfig]:
    """The paper's preset group, or (``random8``) the first random 8-member ensemble of swimmer-random30."""
    if group == "random8":
        return sample_ensembles(1, 8, "random", 30)[0]
    return presets.group(env, group)


def macs(m: MemberConfig, obs: int, act: int) -> tuple[int, int]:
    """Multiply-adds per sample of one actor and one critic forward pass."""
    a = obs * m.hidden1 + m.hidden1 * m.hidden2 + m.hidden2 * act
    c = obs * m.hidden1 + (m.hidden1 + act) * m.hidden2 + m.hidden2
    return a, c


def flop_per_step(members: list[MemberConfig], obs: int, act: int) -> float:
    """Useful FLOP of the gradient updates one env step of one run asks for."""
    return sum(m.replay_steps / m.minibatch * 2 * m.minibatch * (4 * a + 7 * c)
               for m, (a, c) in zip(members, (macs(m, obs, act) for m in members)))


def rate(step: Callable[[], None], seconds: float, warm: int = 2) -> float:
    """Calls per second of ``step`` over about ``seconds`` (at least 3 calls) after ``warm`` calls."""
    for _ in range(warm):
        step()
    n, t0 = 0, time.perf_counter()
    while n < 3 or time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - t0)


def peak_gflops(seconds: float) -> float:
    """One thread's float32 matmul rate on large matrices."""
    x, y = torch.randn(2048, 2048), torch.randn(2048, 2048)
    return rate(lambda: x @ y, seconds) * 2 * 2048**3 / 1e9


# ------------------------------------------------------------------------------------ (a) looped reference
# The per-member loop is wqe.rl.reference: the authors' structure (separate modules and optimisers per member),
# the same code the tests hold the stacked path equal to.
def loop_select(ensemble: ReferenceEnsemble, obs: np.ndarray) -> np.ndarray:
    """The looped ensemble action: every actor proposes, every critic scores the n proposals (Eqs. 7-9)."""
    return ensemble.act(torch.as_tensor(obs, dtype=torch.float32))[0].numpy().astype(np.float64)


class Harness:
    """R env copies and their replay rows (on ``device``), filled with ``fill`` random transitions: what both
    trainers step."""

    def __init__(self, env: str, runs: int, device: str = "cpu", fill: int = FILL) -> None:
        self.venv, self.runs = make_vector(env, runs), runs
        space = self.venv.single_action_space
        self.obs_dim, self.act_dim = self.venv.single_observation_space.shape[0], space.shape[0]
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.buffer = ReplayBuffer(50_000, self.obs_dim, self.act_dim, device=device, runs=runs)
        self.obs = self.venv.reset(seed=list(range(runs)))[0]
        rng = np.random.default_rng(1)
        for _ in range(fill):
            self.env_step(rng.uniform(self.low, self.high, size=(runs, self.act_dim)))

    def env_step(self, a: np.ndarray) -> None:
        """Step every copy with actions ``[R, act]`` and store the transitions."""
        nxt, r, term, trunc, info = self.venv.step(a.astype(np.float32))
        self.buffer.add(self.obs, a, r, final_observations(nxt, info), term)
        self.obs = nxt  # autoreset: where an episode ended, nxt is the next episode's first observation


class LoopTrainer(Harness):
    """One run trained the looped way: per-member acting, per-member updates, the same W step as wqe."""

    def __init__(self, env: str, members: list[MemberConfig]) -> None:
        super().__init__(env, 1)
        torch.manual_seed(0)
        self.ensemble = ReferenceEnsemble.build(members, self.obs_dim, self.act_dim, self.high)
        self.gen = torch.Generator().manual_seed(0)
        self.noise = OUNoise(self.act_dim, 0.15, 1.0, np.random.default_rng(0))

    def sample(self, b: int) -> tuple[torch.Tensor, ...]:
        """b replayed transitions of the one run."""
        batch = self.buffer.sample(b, self.gen)
        return batch.obs[0], batch.act[0], batch.rew[0], batch.next_obs[0], batch.not_done[0]

    def step(self) -> None:
        a = np.clip(loop_select(self.ensemble, self.obs[0]) + self.noise.sample(), self.low, self.high)
        self.env_step(a[None])
        self.ensemble.train_step(self.sample)


# --------------------------------------------------------------------------------------------- (b)-(d) wqe
class PackTrainer(Harness):
    """R runs of wqe's trainer loop in lockstep (online mode, softmax_tderror): the steps ``train_runs`` takes."""

    def __init__(self, env: str, members: list[MemberConfig], runs: int, layout: str = "group",
                 precision: str = "fp32", device: str = "cpu", fill: int = FILL) -> None:
        super().__init__(env, runs, device, fill)
        self.members, self.layout, self.device = members, layout, device
        self.set_precision(precision)

    def set_precision(self, precision: str) -> None:
        """A new pack (the same seeds) in ``precision``, stepping the same env copies and replay rows."""
        runs = self.runs
        self.pack = EnsemblePack([self.members] * runs, self.obs_dim, self.act_dim, self.high,
                                 ["softmax_tderror"] * runs, [1e-4] * runs, ["scaled"] * runs, list(range(runs)),
                                 self.device, self.layout, precision=precision)
        self.gens = [torch.Generator().manual_seed(r) for r in range(runs)]
        self.noises = [OUNoise(self.act_dim, 0.15, 1.0, np.random.default_rng(r)) for r in range(runs)]

    def step(self) -> None:
        a = self.pack.act(self.obs)[0] + np.stack([nz.sample() for nz in self.noises])
        self.env_step(np.clip(a, self.low, self.high))
        self.pack.train_step(self.buffer, self.gens)


# ----------------------------------------------------------------------------------------- action selection
def selection_latency(env: str, members: list[MemberConfig], seconds: float) -> tuple[float, float, float]:
    """Microseconds per ensemble action: looped, batched (one run), and per run in a pack of 8."""
    venv = make_vector(env, 1)
    obs_dim, act_dim = venv.single_observation_space.shape[0], venv.single_action_space.shape[0]
    high = venv.single_action_space.high.astype(np.float64)
    loop = ReferenceEnsemble.build(members, obs_dim, act_dim, high)
    obs = np.random.default_rng(0).normal(size=(8, obs_dim)).astype(np.float32)
    one = EnsemblePack([members], obs_dim, act_dim, high, ["softmax_tderror"], [1e-4], ["scaled"], [0])
    eight = EnsemblePack([members] * 8, obs_dim, act_dim, high, ["softmax_tderror"] * 8, [1e-4] * 8,
                         ["scaled"] * 8, list(range(8)))
    t_loop = 1e6 / rate(lambda: loop_select(loop, obs[0]), seconds, warm=20)
    t_one = 1e6 / rate(lambda: one.act(obs[:1]), seconds, warm=20)
    t_eight = 1e6 / rate(lambda: eight.act(obs), seconds, warm=20) / 8
    return t_loop, t_one, t_eight


# -------------------------------------------------------------------------------------------------- SB3
SB3_SCRIPT = r"""
import sys, time, numpy as np, torch, gymnasium as gym
import wqe.envs  # registers the GRL tasks
from stable_baselines3 import DDPG
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
torch.set_num_threads(1); torch.set_flush_denormal(True)
env_id, h1, h2, lr_a, lr_c, gamma, batch, grad_steps, tau, steps = sys.argv[1:]
env = gym.make(env_id)
act = env.action_space.shape[0]
# OU sigma 1 in action units per step (the paper's noise), theta 0.15; dt=1 gives x += theta (0 - x) + sigma N.
noise = OrnsteinUhlenbeckActionNoise(np.zeros(act), np.ones(act), theta=0.15, dt=1.0)
model = DDPG("MlpPolicy", env, learning_rate=float(lr_c), buffer_size=100_000, learning_starts=1000,
             batch_size=int(batch), tau=float(tau), gamma=float(gamma), train_freq=1,
             gradient_steps=int(grad_steps), action_noise=noise, seed=0, device="cpu",
             policy_kwargs=dict(net_arch=dict(pi=[int(h1), int(h2)], qf=[int(h1), int(h2)])))
model.learn(1000 + 20)  # the random warm-up phase, and the first updates
t0 = time.perf_counter()
model.learn(int(steps), reset_num_timesteps=False)
print(int(steps) / (time.perf_counter() - t0))
"""


def bench_python(package: str = "stable-baselines3", module: str | None = None) -> Path:
    """The python of the benchmarks' own venv (``benchmarks/.venv-sb3``, over the project's site-packages) with
    ``package`` installed into it on first use; never the project's environment."""
    venv = HERE / ".venv-sb3"
    py = venv / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    module = module or package.replace("-", "_")
    if subprocess.run([str(py), "-c", f"import {module}"], capture_output=True).returncode != 0:
        print(f"installing {package} into benchmarks/.venv-sb3 (the benchmarks' own environment) ...", flush=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", package], check=True)
    return py


def sb3_python() -> Path:
    """The python of the benchmarks' venv with Stable-Baselines3."""
    return bench_python("stable-baselines3")


def sb3_rate(env_id: str, m: MemberConfig, steps: int) -> float | None:
    """Training-phase env steps/s of SB3's DDPG with member m's hyperparameters, in its own venv."""
    py = sb3_python()
    # SB3's DDPG has one learning rate for actor and critic (it resets both every update): the critic's.
    args = [env_id, m.hidden1, m.hidden2, m.lr_actor, m.lr_critic, m.discount, m.minibatch,
            int(m.replay_steps // m.minibatch), m.tau, steps]
    out = subprocess.run([str(py), "-c", SB3_SCRIPT, *map(str, args)], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(Path(aggregation.__file__).resolve().parents[1])})
    if out.returncode != 0:
        print(f"SB3 failed: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
        return None
    return float(out.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds per measurement")
    ap.add_argument("--runs", default="1,8,30", help="pack sizes R to measure")
    ap.add_argument("--cases", default="pendulum:3good,pendulum:1good7bad,halfcheetah:3good,swimmer:random8")
    ap.add_argument("--precision", default="fp32,bf16", help="precisions of the wqe rows")
    ap.add_argument("--no-sb3", action="store_true")
    ap.add_argument("--no-compile", action="store_true")
    args = ap.parse_args()
    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as in every training process
    sizes = [int(x) for x in args.runs.split(",")]
    precisions = args.precision.split(",")
    cases = [tuple(c.split(":")) for c in args.cases.split(",")]
    peak = peak_gflops(args.seconds)
    print(f"one-thread float32 matmul peak: {peak:.1f} GFLOP/s   (torch {torch.__version__}, {args.seconds:g} s "
          f"per measurement)\n", flush=True)

    print("training phase: env steps/s per run, run-steps/s vs the looped reference, useful FLOP/s % of peak")
    print(f"{'case':<22} {'variant':<14} {'steps/s/run':>11} {'x loop':>7} {'% peak':>7} {'x fp32':>7}")
    for env, group in cases:
        members = case_members(env, group)
        loop = LoopTrainer(env, members)
        flop = flop_per_step(members, loop.obs_dim, loop.act_dim)
        r_loop = rate(loop.step, args.seconds)
        rows = [("(a) loop", 1, r_loop, "")]
        for r in sizes:
            fp32 = None
            for prec in precisions:
                v = rate(PackTrainer(env, members, r, precision=prec).step, args.seconds)
                fp32 = v if prec == "fp32" else fp32
                rows.append((f"R={r} {prec}", r, v, f"{v / fp32:7.2f}" if fp32 and prec != "fp32" else ""))
        for name, r, v, vs in rows:
            print(f"{env + ' ' + group:<22} {name:<14} {v:11.2f} {r * v / r_loop:7.2f} "
                  f"{100 * r * v * flop / 1e9 / peak:6.1f}% {vs}", flush=True)

    print("\nlayouts at R=8: separate groups per architecture vs ReLU members zero-padded into one program")
    print(f"{'case':<22} {'programs':>9} {'group steps/s':>13} {'pad steps/s':>11} {'pad/group':>9}")
    for env, group in cases:
        members = case_members(env, group)
        g, p = PackTrainer(env, members, 8, "group"), PackTrainer(env, members, 8, "pad")
        if len(p.pack.groups) == len(g.pack.groups):
            print(f"{env + ' ' + group:<22} {len(g.pack.groups):>4} = {len(p.pack.groups):<2} (nothing to pad)")
            continue
        rg, rp = rate(g.step, args.seconds), rate(p.step, args.seconds)
        print(f"{env + ' ' + group:<22} {len(g.pack.groups):>4} > {len(p.pack.groups):<2} {rg:13.2f} {rp:11.2f} {rp / rg:9.2f}",
              flush=True)

    print("\naction selection, 8 members, us per action (one observation in, one action out)")
    print(f"{'members':<22} {'loop':>8} {'batched':>8} {'per run, R=8':>13}")
    for env, group in (("pendulum", "1good7bad"), ("swimmer", "random8")):
        t = selection_latency(env, case_members(env, group), args.seconds)
        print(f"{env + ' ' + group:<22} {t[0]:8.0f} {t[1]:8.0f} {t[2]:13.0f}", flush=True)

    if not args.no_compile:
        import wqe.rl.ddpg as ens_mod  # where the stacked forward passes are called
        import wqe.rl.networks as net_mod

        env, group = "pendulum", "3good"
        members = case_members(env, group)
        eager = rate(PackTrainer(env, members, 8).step, args.seconds)
        torch._dynamo.reset()
        ens_mod.actor_forward = torch.compile(net_mod.actor_forward, dynamic=False)
        ens_mod.critic_forward = torch.compile(net_mod.critic_forward, dynamic=False)
        trainer = PackTrainer(env, members, 8)
        t0 = time.perf_counter()
        for _ in range(3):
            trainer.step()
        compile_s = time.perf_counter() - t0
        compiled = rate(trainer.step, args.seconds)
        ens_mod.actor_forward, ens_mod.critic_forward = net_mod.actor_forward, net_mod.critic_forward
        print(f"\ntorch.compile of the stacked forward passes, {env} {group}, R=8: eager {eager:.2f}, compiled "
              f"{compiled:.2f} steps/s ({compiled / eager:.2f}x), first 3 steps with compilation {compile_s:.1f} s")

    if not args.no_sb3:
        print("\nStable-Baselines3 DDPG, the good member's hyperparameters, one run (training phase)")
        for env, group in (("pendulum", "3good"), ("halfcheetah", "3good")):
            m = case_members(env, group)[0]
            env_id = resolve_env(env).env_id
            v = sb3_rate(env_id, m, 300 if env == "pendulum" else 150)
            for prec in precisions:
                single = rate(PackTrainer(env, [m], 1, precision=prec).step, args.seconds)
                eight = rate(PackTrainer(env, [m], 8, precision=prec).step, args.seconds)
                if v is not None:
                    print(f"{env:<12} {m.short():<44} SB3 {v:6.1f} steps/s; wqe {prec} best_single R=1 {single:6.1f} "
                          f"({single / v:.2f}x), R=8 {eight:6.1f} per run ({8 * eight / v:.2f}x in run-steps/s)",
                          flush=True)


if __name__ == "__main__":
    main()
