"""The cost curve: env steps/s per run as a function of pack size R and member width, fp32 and bf16.

Usage: python benchmarks/cost_curve.py [--runs 1,2,4,8,16,32,64] [--widths 50,100,200,400]
       [--precision fp32,bf16] [--seconds S] [--csv PATH] [--png PATH]

The ensemble is three ReLU members of ``W-W`` hidden units with the pendulum 3good schedule (batch 16, 64
replayed transitions per step: 4 updates per member per step), on the pendulum, in the training phase of the
real loop (``bench.PackTrainer``: acting, OU noise, env step, replay insert, updates, W step), one torch thread.
Printed per point: steps/s per run, run-steps/s (R x steps/s, what a worker process delivers), the speed-up
over R = 1 at that width and precision, and the pack's working set: every stacked tensor an update touches
(master weights, targets, Adam moments, bf16 copies), against the core's L2 cache (``lscpu``) and one
thread's read bandwidth by tensor size (where the L2 and the last-level cache end). The PNG is
drawn with matplotlib from the benchmarks' own venv (``benchmarks/.venv-sb3``, made on first use), never a
dependency of wqe.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import time
from pathlib import Path

import torch

from bench import HERE, PackTrainer, bench_python, rate
from wqe.rl.config import MemberConfig
from wqe.rl.hardware import machine_description


def members(width: int) -> list[MemberConfig]:
    """Three ReLU members of width-width units on pendulum 3good's schedule (lrs and taus as its members)."""
    base = dict(hidden1=width, hidden2=width, activation="relu", minibatch=16, replay_steps=64, reward_scale=0.1,
                discount=0.99)
    return [MemberConfig(**base, lr_actor=1e-4, lr_critic=1e-3, interval=10),
            MemberConfig(**base, lr_actor=1e-4, lr_critic=1e-3, interval=1, tau=0.001),
            MemberConfig(**base, lr_actor=1e-4, lr_critic=1e-4, interval=100)]


def working_set_mb(trainer: PackTrainer) -> float:
    """MB of the stacked tensors an update round reads or writes: networks, targets, Adam moments, copies."""
    total = 0
    for g in trainer.pack.groups:
        for name, ps in g.parameters().items():
            total += sum(p.nelement() * p.element_size() for p in ps)
            total += sum(c.nelement() * c.element_size() for c, p in zip(g.mp.const(name), ps)
                         if c.data_ptr() != p.data_ptr())
        for opt in (g.opt_actor, g.opt_critic):
            total += sum(t.nelement() * t.element_size() for t in opt.m + opt.v)
    return total / 2**20


def l2_cache() -> str:
    """The L2 line of ``lscpu`` (per-core L2 is where a small-batch update's weights stop fitting)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    except OSError:
        return "unknown"
    return next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("L2")), "unknown")


def read_bandwidth(sizes_mb: tuple[float, ...] = (1, 2, 4, 8, 16, 32, 64, 128, 256)) -> list[tuple[float, float]]:
    """One thread's read rate (GB/s) of a float32 tensor of each size: where the caches end on this machine."""
    out = []
    for mb in sizes_mb:
        x = torch.ones(int(mb * 2**20 / 4))
        for _ in range(2):
            x.sum()
        reps = max(3, int(256 / mb))
        t0 = time.perf_counter()
        for _ in range(reps):
            x.sum()
        out.append((mb, mb / 1024 / ((time.perf_counter() - t0) / reps)))
    return out


PLOT = r"""
import csv, sys
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
rows = list(csv.DictReader(open(sys.argv[1])))
fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
for ax, key, label in ((axes[0], "steps_per_s_per_run", "env steps/s per run"),
                       (axes[1], "run_steps_per_s", "run-steps/s of the process (R x per run)")):
    for (w, prec) in sorted({(int(r["width"]), r["precision"]) for r in rows}):
        pts = sorted((int(r["runs"]), float(r[key])) for r in rows if int(r["width"]) == w and r["precision"] == prec)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ls="-" if prec == "fp32" else "--",
                label=f"{w}-{w} {prec}")
    ax.set_xscale("log", base=2); ax.set_yscale("log"); ax.set_xlabel("pack size R (runs per process)")
    ax.set_ylabel(label); ax.grid(True, which="both", alpha=0.3)
axes[1].legend(fontsize=7, ncol=2)
fig.suptitle("wqe cost curve: pendulum, 3 ReLU members W-W, batch 16, 4 updates/step, one thread")
fig.tight_layout(); fig.savefig(sys.argv[2], dpi=110)
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", default="1,2,4,8,16,32,64")
    ap.add_argument("--widths", default="50,100,200,400")
    ap.add_argument("--precision", default="fp32,bf16")
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds per point")
    ap.add_argument("--csv", type=Path, default=HERE / "cost_curve.csv")
    ap.add_argument("--png", type=Path, default=HERE / "cost_curve.png")
    args = ap.parse_args()
    print(f"machine: {machine_description()}", flush=True)  # every table names the machine it was measured on
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    print(f"L2 cache: {l2_cache()}; torch {torch.__version__}, one thread, {args.seconds:g} s per point")
    print("read bandwidth by working-set size (where the caches end): " +
          ", ".join(f"{mb:g} MB {gbs:.0f} GB/s" for mb, gbs in read_bandwidth()), flush=True)
    print(f"{'width':>5} {'prec':>5} {'R':>3} {'steps/s/run':>11} {'run-steps/s':>11} {'x R=1':>6} {'set MB':>7}")
    rows = []
    for width in (int(w) for w in args.widths.split(",")):
        for prec in args.precision.split(","):
            base = None
            for r in (int(x) for x in args.runs.split(",")):
                trainer = PackTrainer("pendulum", members(width), r, precision=prec)
                v = rate(trainer.step, args.seconds)
                base = v if base is None else base
                row = dict(width=width, precision=prec, runs=r, steps_per_s_per_run=round(v, 3),
                           run_steps_per_s=round(r * v, 2), speedup_vs_r1=round(r * v / base, 3),
                           working_set_mb=round(working_set_mb(trainer), 2))
                rows.append(row)
                print(f"{width:>5} {prec:>5} {r:>3} {v:11.2f} {r * v:11.1f} {row['speedup_vs_r1']:6.2f} "
                      f"{row['working_set_mb']:7.1f}", flush=True)
                del trainer
    with open(args.csv, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {args.csv}")
    out = subprocess.run([str(bench_python("matplotlib")), "-c", PLOT, str(args.csv), str(args.png)],
                         capture_output=True, text=True)
    print(f"wrote {args.png}" if out.returncode == 0 else f"plot failed: {out.stderr.strip()[-300:]}")


if __name__ == "__main__":
    sys.exit(main())
