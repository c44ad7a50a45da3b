"""What a study spec costs on this machine, measured on its own ensembles the way workers pack them.

Usage: python benchmarks/spec_cost.py [--spec paper-mini] [--steps 1000] [--pack 8]
For each ensemble of the spec (a preset, inline or best-single group; the first two random draws of a random
study) it trains one pack of ``--pack`` of that ensemble's runs (their configs as the study stores them: the
aggregations and modes mixed, as a worker claims them) for ``--steps`` steps past the observation phase, and
prints each group's worker seconds per run at the spec's length and the spec's total in CPU-hours, with the
wall time it would take on 2 and 16 worker processes if they were kept busy.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import torch

from wqe.rl.config import TrainConfig
from wqe.rl.hardware import machine_description
from wqe.rl.trainer import train_runs
from wqe.study.spec import expand, find_spec, parse_spec


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default="paper-mini")
    ap.add_argument("--steps", type=int, default=1000, help="training steps measured per pack")
    ap.add_argument("--pack", type=int, default=8)
    args = ap.parse_args()
    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    torch.set_num_threads(1)
    spec = parse_spec(find_spec(args.spec).read_text())
    plans, runs = expand(spec)
    by_ens: dict[int, list] = defaultdict(list)
    for r in runs:
        by_ens[r.ensemble].append(r)
    total = 0.0
    print(f"{args.spec}: {len(runs)} runs; each group measured as one pack of up to {args.pack} of its runs, "
          f"{args.steps} steps past the observation phase")
    measured: dict[tuple[str, str], float] = {}
    for ix, plan in enumerate(plans):
        mine = by_ens[ix]
        key = (plan.env, plan.group if not plan.group.startswith("random-") else "random")
        if key not in measured:
            part = mine[:args.pack]
            obs = max(m.observation_steps for m in plan.members)

            def timed(n: int) -> float:
                cfgs = [TrainConfig(**{**r.config, "steps": n, "test_interval": 10**6, "test_steps": None})
                        for r in part]
                t0 = time.perf_counter()
                train_runs(cfgs, [plan.members] * len(part), device="cpu")
                return time.perf_counter() - t0

            per_run = (timed(obs + args.steps) - timed(obs)) / len(part)
            measured[key] = per_run * spec.steps_for(plan.env) / args.steps
            print(f"  {plan.env:10s} {key[1]:22s} {len(plan.members)} members: {measured[key]:7.1f} s per run "
                  f"of {spec.steps_for(plan.env)} steps ({len(mine)} runs)", flush=True)
        total += measured[key] * len(mine)
    print(f"  total {total / 3600:.2f} CPU-h: {total / 2 / 60:.0f} min on 2 workers, {total / 16 / 60:.0f} min on 16 "
          "(training only: test episodes, the random phase and the store add to it)")


if __name__ == "__main__":
    main()
