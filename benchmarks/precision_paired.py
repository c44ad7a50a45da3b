"""Does bf16 learn what fp32 learns? The same seeds trained in both precisions, compared pair by pair.

Usage: python benchmarks/precision_paired.py [--env pendulum] [--group best_single] [--seeds 20] [--steps 30000]
       [--pack 10] [--workers 2] [--aggregation softmax_tderror] [--csv PATH]

Each seed is one run in fp32 and one in bf16 with every random stream the same (initialisation, replay,
noise, env), so the pair differs only by the precision of the matrix products; packs of ``--pack`` runs train
in ``--workers`` processes. Printed: every pair's final performance (the mean of the last ``metric_window``
test returns, the paper's metric), the paired difference bf16 - fp32 with its Student-t 95% CI, and whether
the CI lies inside the bound.

The bound, fixed before any run: +-5% of what fp32 learns, ``0.05 * (mean fp32 final - mean fp32 first test)``
(the first test is the untrained ensemble). Why 5%: a precision that moves performance by less than 5% of
the learning cannot change which method wins a table of the paper's (its aggregations differ by 10-40% of the
learned return). On a task whose seeds agree closely this bound can exceed the seed-to-seed spread (pendulum
best_single: bound 197, seed sd 76), so read the CI's own width too: it says how large a difference the
sample rules out. A CI inside the bound says "no difference that matters, measured"; a CI that crosses it says
the sample cannot tell, and bf16 stays opt-in.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def train_pack(job: tuple[str, str, str, int, list[int], str]) -> list[tuple[int, float, float]]:
    """Train one pack: (seed, final performance, first test return) per run."""
    import torch

    from wqe.rl import presets
    from wqe.rl.config import train_config
    from wqe.rl.trainer import train_runs

    env, group, precision, steps, seeds, aggregation = job
    torch.set_num_threads(1)
    members = presets.group(env, group)
    cfgs = [train_config(env=env, steps=steps, seed=s, precision=precision, aggregation=aggregation)
            for s in seeds]
    results = train_runs(cfgs, [members] * len(cfgs), device="cpu")
    return [(s, r.performance, r.tests[0].ret) for s, r in zip(seeds, results)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="pendulum")
    ap.add_argument("--group", default="best_single")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--pack", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--aggregation", default="softmax_tderror")
    ap.add_argument("--csv", type=Path, default=HERE / "precision_paired.csv")
    args = ap.parse_args()
    from wqe.analysis.stats import paired_difference
    from wqe.rl.hardware import machine_description

    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on

    seeds = list(range(args.seeds))
    # fp32 and bf16 packs alternate, so both precisions train beside the same load.
    jobs = [(args.env, args.group, p, args.steps, seeds[i:i + args.pack], args.aggregation)
            for i in range(0, len(seeds), args.pack) for p in ("fp32", "bf16")]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        out = pool.map(train_pack, jobs, chunksize=1)
    by = {"fp32": {}, "bf16": {}}
    for job, rows in zip(jobs, out):
        for s, perf, first in rows:
            by[job[2]][s] = (perf, first)
    fp32 = np.array([by["fp32"][s][0] for s in seeds])
    bf16 = np.array([by["bf16"][s][0] for s in seeds])
    first = np.array([by["fp32"][s][1] for s in seeds])
    with open(args.csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "fp32", "bf16", "fp32_first_test"])
        w.writerows(zip(seeds, fp32.round(3), bf16.round(3), first.round(3)))
    print(f"{args.env} {args.group}, {args.aggregation}, {args.steps} steps, {len(seeds)} seeds "
          f"(final performance = mean of the last test returns)")
    print(f"{'seed':>4} {'fp32':>9} {'bf16':>9} {'bf16-fp32':>9}")
    for s, a, b in zip(seeds, fp32, bf16):
        print(f"{s:>4} {a:9.1f} {b:9.1f} {b - a:9.1f}")
    d = paired_difference(bf16, fp32)
    bound = 0.05 * (fp32.mean() - first.mean())
    inside = -abs(bound) < d.ci_low and d.ci_high < abs(bound)
    print(f"fp32 mean {fp32.mean():.1f} (sd {fp32.std(ddof=1):.1f}), bf16 mean {bf16.mean():.1f} "
          f"(sd {bf16.std(ddof=1):.1f}); untrained first test {first.mean():.1f}")
    print(f"paired difference bf16 - fp32: {d.mean:.1f}, 95% CI [{d.ci_low:.1f}, {d.ci_high:.1f}], n = {d.n}; "
          f"bound +-{abs(bound):.1f} (5% of what fp32 learns): {'INSIDE' if inside else 'NOT inside'}")
    print(f"wrote {args.csv}")


if __name__ == "__main__":
    main()
