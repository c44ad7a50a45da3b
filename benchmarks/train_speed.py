"""Training speed of the paper's ensembles on this machine, in the real trainer, alone and packed.

Usage: python benchmarks/train_speed.py [--steps N] [--runs 1,8] [--threads T] [--envs pendulum,Hopper-v5]
       [--groups best_single,3good,1good7bad,mixed]
Prints, per env, group and pack size R, the env steps/s of each run in the training phase (the random
observation phase timed separately and subtracted) and the CPU-hours one run of the paper's length costs on
one worker process at that rate (a pack of R runs trains R runs at once, so a run costs 1/R of the pack's
time). The study specs' cost comments come from these numbers.
"""

from __future__ import annotations

import argparse
import time

import torch

from wqe.rl import presets
from wqe.rl.config import train_config
from wqe.rl.hardware import machine_description
from wqe.rl.trainer import train_runs
from wqe.study.sampling import sample_ensembles

#: A run's length in the specs: the paper's tasks, and hopper-random's.
PAPER_STEPS = {"pendulum": 200_000, "cartpole": 200_000, "halfcheetah": 1_200_000, "swimmer": 500_000,
               "Hopper-v5": 300_000}


def rate(env: str, members: list, steps: int, runs: int) -> float:
    """Training-phase env steps per second of each of ``runs`` runs in one pack."""
    obs = max(m.observation_steps for m in members)

    def timed(n: int) -> float:
        cfgs = [train_config(env=env, steps=n, seed=s, test_interval=10**6) for s in range(runs)]
        t0 = time.perf_counter()
        train_runs(cfgs, [members] * runs, device="cpu")
        return time.perf_counter() - t0

    t_obs = timed(obs)
    return steps / (timed(obs + steps) - t_obs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400, help="training steps measured per case (whole episodes)")
    ap.add_argument("--runs", default="1,8", help="pack sizes")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--envs", default=",".join(PAPER_STEPS), help="which envs to measure")
    ap.add_argument("--groups", default="best_single,3good,1good7bad", help="which preset groups (e.g. mixed)")
    args = ap.parse_args()
    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    torch.set_num_threads(args.threads)
    cases = [(e, g, presets.group(e, g)) for e in ("pendulum", "cartpole", "halfcheetah")
             for g in args.groups.split(",")]
    cases.append(("swimmer", "random 8", sample_ensembles(1, 8, "random", 30)[0]))
    # hopper-random's first three ensembles (its seed 40 draw), a task that terminates
    cases += [("Hopper-v5", f"random-{k:02d}", e) for k, e in enumerate(sample_ensembles(20, 4, "random", 40)[:3])]
    cases = [c for c in cases if c[0] in args.envs.split(",")]
    print(f"{'env':<12} {'group':<12} {'R':>3} {'steps/s per run':>16} {'CPU-h per paper-length run':>27}")
    for env, name, members in cases:
        steps = args.steps if env in ("pendulum", "cartpole") else max(args.steps, 1000)
        for r in (int(x) for x in args.runs.split(",")):
            v = rate(env, members, steps, r)
            print(f"{env:<12} {name:<12} {r:>3} {v:16.2f} {PAPER_STEPS[env] / (r * v) / 3600:27.2f}", flush=True)


if __name__ == "__main__":
    main()
