"""Where a pack's time goes: torch's profiler over the training phase, grouped into what the time is spent on.

Usage: python benchmarks/profile_pack.py [--cases pendulum:3good,halfcheetah:3good] [--runs 8]
       [--precision fp32,bf16] [--steps 10] [--top 12]

Per case and precision: the wall time per env step, and its split into
- matrix products (``bmm``, ``baddbmm``): the arithmetic;
- Adam (the fused kernel over every member's parameters and moments);
- precision casts (``copy_``/``to`` between fp32 and bf16: refreshing the bf16 copies, weight gradients back to fp32);
- other tensor ops (activations and their gradients, sums, gathers, concatenations, the soft update);
- outside torch ops: Python, the env step, numpy (wall time minus the ops' own time);
then the ``--top`` ops by their own time with their input shapes. The profiler adds its own overhead
(about 10-30% here), so read the shares, not the absolute times.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import torch
from torch.profiler import ProfilerActivity, profile

from bench import PackTrainer, case_members
from wqe.rl.hardware import machine_description

MATMUL = {"aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm"}


def category(name: str, shapes: list) -> str:
    """The bucket an op's own time goes into."""
    if name in MATMUL:
        return "matrix products"
    if name == "aten::_fused_adam_":
        return "Adam"
    if name in ("aten::copy_", "aten::_to_copy") and shapes and len(shapes[0]) == 3 and len(shapes) > 1:
        return "copies (casts, gathers)"
    return "other tensor ops"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="pendulum:3good,halfcheetah:3good")
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--precision", default="fp32,bf16")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--top", type=int, default=12)
    args = ap.parse_args()
    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    for env, group in (c.split(":") for c in args.cases.split(",")):
        for prec in args.precision.split(","):
            trainer = PackTrainer(env, case_members(env, group), args.runs, precision=prec)
            for _ in range(3):
                trainer.step()
            with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    trainer.step()
                wall = time.perf_counter() - t0
            events = prof.key_averages(group_by_input_shape=True)
            buckets: dict[str, float] = defaultdict(float)
            for e in events:
                if e.key.startswith("aten::") or e.key.startswith("autograd::"):
                    buckets[category(e.key, e.input_shapes)] += e.self_cpu_time_total / 1e6
            inside = sum(buckets.values())
            buckets["outside torch ops (Python, env, numpy)"] = max(wall - inside, 0.0)
            print(f"\n{env} {group}, R = {args.runs}, {prec}: {1000 * wall / args.steps:.1f} ms per env step "
                  "(profiled)")
            for k, v in sorted(buckets.items(), key=lambda kv: -kv[1]):
                print(f"  {k:<40} {100 * v / wall:5.1f}%")
            print(f"  top {args.top} ops by own time:")
            top = sorted(events, key=lambda e: -e.self_cpu_time_total)[:args.top]
            for e in top:
                shapes = ", ".join(str(s) for s in e.input_shapes if s)[:70]
                print(f"    {e.key:<26} {100 * e.self_cpu_time_total / 1e6 / wall:5.1f}%  x{e.count:<5} {shapes}")


if __name__ == "__main__":
    main()
