"""Training speed of the paper's ensembles on this machine: env steps per second once training runs.

Usage: python benchmarks/train_speed.py [--steps N] [--threads T]
Prints, per env and group, the steps/s of the training phase (the random observation phase subtracted) and
the hours one run of the paper's length would take at that rate on one worker process.
"""

from __future__ import annotations

import argparse
import time

import torch

from wqe.rl import presets
from wqe.rl.config import train_config
from wqe.rl.trainer import train
from wqe.study.sampling import sample_ensembles

PAPER_STEPS = {"pendulum": 200_000, "cartpole": 200_000, "halfcheetah": 1_200_000, "swimmer": 500_000}


def rate(env: str, members: list, steps: int) -> float:
    """Training-phase env steps per second (observation phase timed separately and subtracted)."""
    obs = max(m.observation_steps for m in members)
    t0 = time.perf_counter()
    train(train_config(env=env, steps=obs, seed=0, test_interval=10**6), members, device="cpu")
    t_obs = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = train(train_config(env=env, steps=obs + steps, seed=0, test_interval=10**6), members, device="cpu")
    return (res.steps - obs) / (time.perf_counter() - t0 - t_obs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400, help="training steps measured per case")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cases = [(e, g, presets.group(e, g)) for e in ("pendulum", "cartpole", "halfcheetah")
             for g in ("best_single", "3good", "1good7bad")]
    cases.append(("swimmer", "random 8", sample_ensembles(1, 8, "random", 30)[0]))
    print(f"{'env':<12} {'group':<12} {'steps/s':>8} {'h per paper-length run':>24}")
    for env, name, members in cases:
        steps = args.steps if env in ("pendulum", "cartpole") else max(args.steps, 1000)
        r = rate(env, members, steps)
        print(f"{env:<12} {name:<12} {r:8.1f} {PAPER_STEPS[env] / r / 3600:24.1f}", flush=True)


if __name__ == "__main__":
    main()
