"""What a tuning study costs on this machine, measured on a sample of its own trials and ensembles.

Usage: python benchmarks/tuning_cost.py [--spec pendulum-tuning] [--trials 8] [--pack 4] [--steps 2000]
Draws ``--trials`` single members from the spec's tuned space (as its tuners' first, random trials are) and
two of its random ensembles, trains each for ``--steps`` steps past the observation phase in packs of
``--pack`` (the way workers pack a tuning study's runs: trials pack with trials of the same smallest
minibatch, an ensemble's aggregations together), and prints the worker seconds per 1000 steps of one trial
and of one ensemble run, their ratio (an ensemble run's compute in trials), and the spec's total in CPU-hours
with every trial run to the end (pruning only lowers it) next to the ensembles' share.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import torch

from wqe.rl.config import train_config
from wqe.rl.hardware import machine_description
from wqe.rl.trainer import pack_key, train_runs
from wqe.study.sampling import sample_ensembles, sample_members
from wqe.study.spec import expand, find_spec, parse_spec


def seconds_per_run(env: str, groups: list[list], steps: int, spec) -> float:  # noqa: ANN001
    """Worker seconds one run of ``steps`` training steps costs, each group trained as one pack (a run's
    share is its pack's time over the pack's runs); the observation phase is timed separately and left out."""
    obs = max(m.observation_steps for g in groups for m in g)

    def timed(n: int) -> float:
        cfgs = [train_config(env=env, steps=n, seed=s, test_interval=10**6, env_options=spec.env_options.get(env, {}))
                for s in range(len(groups))]
        t0 = time.perf_counter()
        train_runs(cfgs, groups, device="cpu")
        return time.perf_counter() - t0

    return (timed(obs + steps) - timed(obs)) / len(groups)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default="pendulum-tuning")
    ap.add_argument("--trials", type=int, default=8, help="trial members sampled")
    ap.add_argument("--pack", type=int, default=4)
    ap.add_argument("--steps", type=int, default=2000, help="training steps measured per case")
    args = ap.parse_args()
    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    torch.set_num_threads(1)
    spec = parse_spec(find_spec(args.spec).read_text())
    env, t = spec.envs[0], spec.tuning
    full = spec.steps_for(env)
    trials = sample_members(args.trials, "random", 12345, spec.members.space)
    by_key: dict[tuple, list] = defaultdict(list)
    for m in trials:
        by_key[pack_key(train_config(env=env, steps=full), [m])].append([m])
    trial_s = []
    for groups in by_key.values():
        for i in range(0, len(groups), args.pack):
            part = groups[i:i + args.pack]
            trial_s += [seconds_per_run(env, part, args.steps, spec)] * len(part)
    trial = sum(trial_s) / len(trial_s) * full / args.steps
    ens_members = sample_ensembles(2, spec.members.size, spec.members.sampler, spec.members.seed,
                                   spec.members.batch_draw, spec.members.space)
    ens = sum(seconds_per_run(env, [e] * len(spec.aggregations), args.steps, spec) for e in ens_members) / 2
    ens = ens * full / args.steps
    n_trials = len(t.tuners) * t.seeds * t.trials
    n_retrain = len(t.tuners) * t.seeds * t.retrain
    n_ens = len(expand(spec)[1])
    total = (n_trials + n_retrain) * trial + n_ens * ens
    print(f"{args.spec}: {env}, {full} steps per run, measured on {args.steps} steps in packs of up to {args.pack}")
    print(f"  one trial run: {trial / 3600:.4f} CPU-h ({trial / full * 1000:.3f} s per 1000 steps)")
    print(f"  one ensemble run ({spec.members.size} members): {ens / 3600:.4f} CPU-h "
          f"({ens / full * 1000:.3f} s per 1000 steps); ratio ensemble / trial = {ens / trial:.2f}")
    print(f"  {n_trials} trials + {n_retrain} retrains + {n_ens} ensemble runs = {total / 3600:.2f} CPU-h "
          f"(ensembles {n_ens * ens / 3600:.2f}); on 2 workers about {total / 2 / 60:.0f} min")


if __name__ == "__main__":
    main()
