"""Does a single wqe TD3 / SAC member learn like Stable-Baselines3's TD3 / SAC with the same hyperparameters?

Usage: python benchmarks/learners_vs_sb3.py [--env Hopper-v5] [--steps 30000] [--seeds 0,1] [--algos td3,sac]

For each algorithm and seed it trains one wqe member (``platform``'s trainer, an ensemble of one) and SB3's
agent with the same hyperparameters and steps: the TD3/SAC papers' defaults as both libraries use them
(256-256 ReLU, Adam 3e-4, tau 0.005, batch 256, gamma 0.99, one update per step, 1000 random steps first;
TD3: policy delay 2, target noise 0.2 clipped at 0.5, Gaussian exploration 0.1; SAC: entropy coefficient
learned from 1 toward -dim(A)). Then both run 10 greedy episodes on fresh seeds and the script prints the
mean return of each, side by side. SB3 lives in its own venv (``benchmarks/.venv-sb3``), never in the
project's environment.

Known differences, by design: wqe's critic joins the action after its first layer (the paper's authors'
architecture), SB3's at the input; wqe initialises Glorot-uniform (Keras, as the authors), SB3 torch's default;
wqe's TD3 exploration is OU with theta 1 (the same independent Gaussian).
"""

from __future__ import annotations

import argparse
import os
import subprocess

import numpy as np
import torch

from bench import sb3_python
from wqe.envs import make_env
from wqe.rl.config import MemberConfig, train_config
from wqe.rl.hardware import machine_description
from wqe.rl.trainer import train

EPISODES = 10

SB3_SCRIPT = r"""
import sys
import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise
torch.set_num_threads(1)
algo, env_id, steps, seed = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
env = gym.make(env_id)
common = dict(learning_rate=3e-4, buffer_size=1_000_000, learning_starts=1000, batch_size=256, tau=0.005,
              gamma=0.99, train_freq=1, gradient_steps=1, policy_kwargs=dict(net_arch=[256, 256]), seed=seed)
if algo == "td3":
    n = env.action_space.shape[0]
    model = TD3("MlpPolicy", env, action_noise=NormalActionNoise(np.zeros(n), 0.1 * np.ones(n)), policy_delay=2,
                target_policy_noise=0.2, target_noise_clip=0.5, **common)
else:
    model = SAC("MlpPolicy", env, ent_coef="auto_1.0", target_entropy="auto", **common)
model.learn(total_timesteps=steps)
rets = []
for k in range(10):
    obs, _ = env.reset(seed=10_000 + k)
    done, ret = False, 0.0
    while not done:
        obs, r, term, trunc, _ = env.step(model.predict(obs, deterministic=True)[0])
        ret += r
        done = term or trunc
    rets.append(ret)
print(float(np.mean(rets)))
"""


def sb3_return(algo: str, env_id: str, steps: int, seed: int) -> float | None:
    """SB3's greedy mean return after ``steps`` steps, trained in the benchmark's own venv."""
    py = sb3_python()
    out = subprocess.run([str(py), "-c", SB3_SCRIPT, algo, env_id, str(steps), str(seed)], capture_output=True,
                         text=True, env={**os.environ})
    if out.returncode != 0:
        print(f"SB3 failed: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
        return None
    return float(out.stdout.strip().splitlines()[-1])


def wqe_return(algo: str, env_id: str, steps: int, seed: int) -> float:
    """wqe's greedy mean return of one member with the same hyperparameters, on the same evaluation seeds."""
    env = make_env(env_id)
    # the algorithm's defaults (rl/config.py ALGO_DEFAULTS), its exploration noise 0.1 of the action half-range
    member = MemberConfig(algo=algo)
    holder: dict = {}

    class Keep:  # the pack's members after training, for a greedy evaluation on SB3's seeds
        def on_episode(self, rec):  # noqa: ANN001, ANN201, D102
            pass

        def on_test(self, point):  # noqa: ANN001, ANN201, D102
            pass

    import wqe.rl.trainer as trainer_mod

    original = trainer_mod.EnsemblePack

    class Spy(original):  # keep a handle on the trained ensemble
        def __init__(self, *a, **k):  # noqa: ANN002, ANN003
            super().__init__(*a, **k)
            holder["pack"] = self

    trainer_mod.EnsemblePack = Spy
    try:
        train(train_config(env=env_id, steps=steps, seed=seed, test_interval=10**6), [member], device="cpu",
              callback=Keep())
    finally:
        trainer_mod.EnsemblePack = original
    pack, rets = holder["pack"], []
    low, high = env.action_space.low, env.action_space.high
    for k in range(EPISODES):
        obs, _ = env.reset(seed=10_000 + k)
        done, ret = False, 0.0
        while not done:
            a = pack.member_actions(np.asarray(obs, np.float32)[None], [0])[0]
            obs, r, term, trunc, _ = env.step(np.clip(a, low, high).astype(np.float32))
            ret += float(r)
            done = term or trunc
        rets.append(ret)
    return float(np.mean(rets))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--algos", default="td3,sac")
    args = ap.parse_args()
    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    torch.set_num_threads(1)
    print(f"{args.env}, {args.steps} steps, greedy mean return over {EPISODES} episodes (seeds 10000-10009)")
    print(f"{'algo':<5} {'seed':>4} {'wqe':>10} {'SB3':>10}")
    for algo in args.algos.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            w, s = wqe_return(algo, args.env, args.steps, seed), sb3_return(algo, args.env, args.steps, seed)
            print(f"{algo:<5} {seed:>4} {w:10.1f} {'-' if s is None else f'{s:10.1f}'}", flush=True)


if __name__ == "__main__":
    main()
