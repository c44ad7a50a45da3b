"""How close ``platform study estimate`` comes to running the study, on this machine.

Usage: python benchmarks/estimate_accuracy.py [SPEC ...] [--workers 2] [--pilot-seconds 3] [--pack 8]
SPEC is a spec name or .toml path, optionally scaled with the ``study create`` overrides:
``NAME:steps=2000,runs=2``. Default: the table of benchmarks/README.md (2026-12-22), about 35 minutes on 2
cores: quickstart as shipped and scaled copies of pendulum-groups (2000 steps, 2 runs per cell), swimmer-mini
(1500 steps: its first 1000 are the random phase) and pendulum-tuning (2000 steps); name full specs to check
them at their own size (swimmer-mini alone is about 95 minutes). For each it creates the study in a temporary SQLite database
(``study create --no-estimate``), runs ``platform study estimate --json``, then ``platform study run --workers
N``, timing the command (wall) and its processes' CPU time (the kernel's, of every child), and prints a
Markdown table of predicted, measured and their ratio with the CPU model and torch's CPU capability.

Run it on a machine nobody else is using: on shared CPUs the wall time measures the neighbours.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_SPECS = ["quickstart", "pendulum-groups:steps=2000,runs=2", "swimmer-mini:steps=1500",
                 "pendulum-tuning:steps=2000"]


def platform(*args: str, cwd: str) -> subprocess.CompletedProcess:
    """``platform ARGS`` in a subprocess (the same wqe as this script's), failing loudly."""
    out = subprocess.run([sys.executable, "-m", "wqe.cli", *args], capture_output=True, text=True, cwd=cwd)
    if out.returncode != 0:
        raise SystemExit(f"platform {' '.join(args)} failed: {out.stderr.strip()[-2000:]}")
    return out


def parse(spec: str) -> tuple[str, list[str]]:
    """``NAME:steps=N,runs=M`` -> (NAME, the ``study create`` options)."""
    name, _, scale = spec.partition(":")
    options = []
    for item in filter(None, scale.split(",")):
        key, _, value = item.partition("=")
        if key not in ("steps", "runs") or not value.isdigit():
            raise SystemExit(f"{spec!r}: scale with steps=N and runs=M only")
        options += [f"--{key}", value]
    return name, options


def measure(spec: str, workers: int, pilot_seconds: float, pack: int) -> dict[str, float]:
    """Estimate one spec's study, then run it: predicted and measured wall and CPU seconds."""
    name, options = parse(spec)
    study = "bench-" + Path(name).stem
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'wqe.db'}"
        platform("study", "create", name, *options, "--name", study, "--no-estimate", "--db", url, cwd=os.getcwd())
        est = json.loads(platform("study", "estimate", study, "--json", "--workers", str(workers), "--pack", str(pack),
                                  "--pilot-seconds", str(pilot_seconds), "--db", url, cwd=tmp).stdout)
        before, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
        platform("study", "run", study, "--workers", str(workers), "--pack", str(pack), "--db", url, cwd=tmp)
        wall, after = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    return {"wall_predicted": est["wall_seconds"], "wall_measured": wall, "cpu_predicted": est["cpu_hours"] * 3600,
            "cpu_measured": cpu, "machine": est["machine"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("specs", nargs="*", default=DEFAULT_SPECS)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--pilot-seconds", type=float, default=3.0)
    ap.add_argument("--pack", type=int, default=8)
    args = ap.parse_args()
    import torch

    from wqe.study.estimate.pilot import cpu_model

    print(f"{cpu_model()}, torch CPU capability {torch.backends.cpu.get_cpu_capability()}, {args.workers} workers, "
          f"pilot {args.pilot_seconds:g} s per pack shape\n")
    print("| study | wall predicted | wall measured | ratio | CPU predicted | CPU measured | ratio |")
    print("|---|---|---|---|---|---|---|")
    for spec in args.specs:
        r = measure(spec, args.workers, args.pilot_seconds, args.pack)
        print(f"| {spec} | {r['wall_predicted']:.0f} s | {r['wall_measured']:.0f} s | "
              f"{r['wall_predicted'] / r['wall_measured']:.2f} | {r['cpu_predicted']:.0f} s | "
              f"{r['cpu_measured']:.0f} s | {r['cpu_predicted'] / r['cpu_measured']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
