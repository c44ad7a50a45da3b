"""A random-ensemble study's runs packed across ensembles vs one ensemble's runs per pack, in the real trainer.

Usage: python benchmarks/mixed_packs.py [--spec swimmer-random30] [--pack 8] [--steps 1000] [--packs 1]

Expands the study spec, forms packs as the queue claims them (``queue.claim_pack``'s rule: the oldest pending
run, its ensemble's other runs, then runs of other ensembles with the same ``trainer.pack_key``), and times
the first ``--packs`` of them two ways on one thread: each ensemble's runs as their own pack (what a random
study trained before packs across ensembles: the two aggregations of one draw), and all of the pack's runs as
one pack. Printed: runs and stacked programs per pack, env steps/s per run, and CPU-hours per run of the
spec's length. The random observation phase is timed separately and subtracted, as in ``train_speed.py``.
"""

from __future__ import annotations

import argparse
import time

import torch

from wqe.rl.config import MemberConfig, train_config
from wqe.rl.hardware import machine_description
from wqe.rl.layout import shape_key
from wqe.rl.trainer import pack_key, train_runs
from wqe.study.spec import expand, find_spec, parse_spec


def queue_packs(spec_name: str, size: int) -> tuple[list[list[tuple[dict, list[MemberConfig], int]]], int]:
    """The spec's runs in the queue's packs of ``size``: (config, members, ensemble index) per run; and steps."""
    path = find_spec(spec_name)
    spec = parse_spec(path.read_text(), path.name)
    ensembles, runs = expand(spec)
    pending = [(r.config, ensembles[r.ensemble].members, r.ensemble) for r in runs]
    keys = [pack_key(train_config(**c), m) for c, m, _ in pending]
    packs = []
    while pending:
        e0, k0 = pending[0][2], keys[0]
        take = ([0] + [i for i, (_, _, e) in enumerate(pending) if i and e == e0])[:size]
        if len(take) < size:  # the queue looks at the 4 x size oldest pending runs of other ensembles
            others = [i for i, (_, _, e) in enumerate(pending) if e != e0][:4 * size]
            take += [i for i in others if keys[i] == k0][:size - len(take)]
        packs.append([pending[i] for i in take])
        pending = [p for i, p in enumerate(pending) if i not in take]
        keys = [k for i, k in enumerate(keys) if i not in take]
    return packs, runs[0].config["steps"]


def rate(runs: list[tuple[dict, list[MemberConfig], int]], steps: int) -> float:
    """Training-phase env steps/s of each run when ``runs`` train as one pack."""
    obs = max(m.observation_steps for m in runs[0][1])

    def timed(n: int) -> float:
        cfgs = [train_config(**{**c, "steps": n, "test_interval": 10**6}) for c, _, _ in runs]
        t0 = time.perf_counter()
        train_runs(cfgs, [m for _, m, _ in runs], device="cpu")
        return time.perf_counter() - t0

    t_obs = timed(obs)
    return steps / (timed(obs + steps) - t_obs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default="swimmer-random30")
    ap.add_argument("--pack", type=int, default=8)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--packs", type=int, default=1)
    args = ap.parse_args()
    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    torch.set_num_threads(1)
    packs, length = queue_packs(args.spec, args.pack)
    print(f"{args.spec}: {sum(len(p) for p in packs)} runs in {len(packs)} packs of up to {args.pack} "
          f"({', '.join(str(len(p)) for p in packs)} runs)")
    for k, pack in enumerate(packs[:args.packs]):
        by_ensemble: dict[int, list] = {}
        for run in pack:
            by_ensemble.setdefault(run[2], []).append(run)
        programs_alone = sum(len({shape_key(m) for m in rs[0][1]}) for rs in by_ensemble.values())
        programs_mixed = len({shape_key(m) for _, ms, _ in pack for m in ms})
        # Before: each ensemble's runs as their own pack, one after another on this thread.
        seconds = sum(len(rs) * args.steps / (len(rs) * rate(rs, args.steps)) for rs in by_ensemble.values())
        before = args.steps * len(pack) / seconds / len(pack)  # run-steps/s over the pack's runs, per run
        after = rate(pack, args.steps)
        h = lambda v: length / (len(pack) * v) / 3600  # noqa: E731 - CPU-h per run: one core, the pack's runs
        print(f"pack {k}: {len(pack)} runs of {len(by_ensemble)} ensembles; stacked programs: "
              f"{programs_alone} as per-ensemble packs, {programs_mixed} packed together")
        print(f"  per-ensemble packs: {before:.2f} env steps/s per run-slot ({h(before):.2f} CPU-h per run); "
              f"one pack: {after:.2f} per run ({h(after):.2f} CPU-h per run); {after / before:.2f}x")


if __name__ == "__main__":
    main()
