"""The GPU check, one command: is wqe's CUDA path right, how fast is it, and what would the paper's studies cost.

Usage: python benchmarks/gpu_check.py [--device cuda] [--sizes 8,30,64,128] [--seconds 3] [--dry-run]

On a machine with one GPU it takes about 5-8 minutes and prints, after the machine
(``wqe.rl.hardware.machine_description``):
1. CUDA tests: the suite's CUDA tests (every test named ``*cuda*``), run by pytest in a subprocess;
2. speed: env steps/s per run in the training phase (``bench.PackTrainer``: acting, OU noise, env step, replay
   insert, every update due, the W step) for packs of R = 8/30/64/128 in fp32 and bf16, on pendulum 3good and
   HalfCheetah 3good (the table), and cartpole 3good and Swimmer random-8 (for the projections);
3. CPU vs CUDA: a CUDA pack's curves and first updates against a CPU pack's of the same seeds, within the
   cross-device tolerance of ``docs/method.md`` ("Across devices");
4. projections: the wall time of the paper-regret and swimmer-random30 studies on this GPU, one worker
   process: every run's steps (``wqe.study.spec.expand``) times the measured seconds per run-step of its
   task's case at the best pack size (at most the runs the task has), scaled by the run's update FLOPs over
   the case's. A projection, not a measurement: test episodes, env-step cost differences between groups and
   the queue's tail are not counted.
With ``$OUT`` set, the report is also written to ``$OUT/gpu_check.md`` and ``$OUT/gpu_check.json``. The exit
status is 1 if the CUDA tests or the CPU-vs-CUDA check fail.

``--dry-run`` runs every step on this machine's device (CPU without CUDA) at tiny sizes: R = 2 and 3, 16-unit
members, a fraction of a second per measurement, CPU against the same device. It checks that the script runs
(``tests/test_benchmarks.py``), not the GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench import PackTrainer, case_members, flop_per_step, rate
from wqe.envs.vector import make_vector
from wqe.rl.config import MemberConfig, train_config
from wqe.rl.ensemble import EnsemblePack
from wqe.rl.hardware import machine_description
from wqe.rl.replay import ReplayBuffer
from wqe.rl.trainer import train_runs
from wqe.study.spec import expand, find_spec, parse_spec

ROOT = Path(__file__).resolve().parents[1]
#: (task, group): the first two make the speed table the issue asks for; all four feed the projections.
CASES = (("pendulum", "3good"), ("halfcheetah", "3good"), ("cartpole", "3good"), ("swimmer", "random8"))
SPECS = ("paper-regret", "swimmer-random30")
#: The cross-device tolerance (docs/method.md, "Across devices"): relative to the largest magnitude.
TOLERANCE = {"fp32": 1e-4, "bf16": 1e-2}
UPDATE_STEPS = 10  # pack steps of the first-updates comparison


class Report:
    """Printed lines, kept for ``$OUT/gpu_check.md``, and the numbers, for ``$OUT/gpu_check.json``."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.data: dict[str, Any] = {}

    def say(self, text: str = "") -> None:
        """Print a line (and keep it)."""
        print(text, flush=True)
        self.lines.append(text)

    def section(self, title: str) -> None:
        """Start a section of the report (the previous one's seconds are kept in the data)."""
        now = time.perf_counter()
        if self.lines and hasattr(self, "_title"):
            self.data.setdefault("section_seconds", {})[self._title] = round(now - self._start, 1)
        self._title, self._start = title, now
        self.say()
        self.say(f"## {title}")

    def write(self, folder: str | None) -> None:
        """Write the report under ``folder`` (``$OUT``), if given."""
        if not folder:
            return
        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        (out / "gpu_check.md").write_text("\n".join(self.lines) + "\n")
        (out / "gpu_check.json").write_text(json.dumps(self.data, indent=1, default=str))
        print(f"wrote {out / 'gpu_check.md'} and {out / 'gpu_check.json'}")


def tiny(members: list[MemberConfig]) -> list[MemberConfig]:
    """The members at 16 units per layer (a dry run's shapes; schedules and batches as they were)."""
    return [m.model_copy(update={"hidden1": 16, "hidden2": 16}) for m in members]


def cuda_tests(rep: Report) -> bool:
    """Run every test named ``*cuda*`` in the suite with pytest in a subprocess; True if none failed."""
    files = [str(p) for p in sorted((ROOT / "tests").glob("test_*.py")) if "cuda" in p.read_text()]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "platform"), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", "-k", "cuda", *files]
    rep.say(f"$ pytest -q -rs -k cuda {' '.join(Path(f).name for f in files)}")
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:  # the device's minutes are few: say so and go on to the measurements
        rep.say("  the CUDA tests did not finish within 300 s")
        rep.data["cuda_tests"] = {"returncode": None, "summary": "timed out after 300 s", "files": files}
        return False
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    summary = lines[-1] if lines else (out.stderr.strip().splitlines() or ["no output"])[-1]
    for ln in lines:
        if ln.startswith(("FAILED", "ERROR", "SKIPPED")):
            rep.say(f"  {ln}")
    rep.say(f"  {summary} (exit {out.returncode}, {time.perf_counter() - t0:.0f} s)")
    rep.data["cuda_tests"] = {"returncode": out.returncode, "summary": summary, "files": files}
    return out.returncode == 0


def speeds(rep: Report, dev: str, sizes: list[int], seconds: float, dry: bool) -> list[dict[str, Any]]:
    """Env steps/s per run of each case, pack size and precision, in the training phase."""
    rows = []
    rep.say(f"training phase on {dev}, {seconds:g} s per measurement; run-steps/s = R x steps/s per run")
    rep.say("| case | R | fp32 steps/s per run | fp32 run-steps/s | bf16 steps/s per run | bf16 run-steps/s | "
            "bf16 / fp32 |")
    rep.say("|---|---|---|---|---|---|---|")
    for env, group in CASES:
        members = case_members(env, group)
        members = tiny(members) if dry else members
        for r in sizes:
            got, trainer = {}, None
            for p in ("fp32", "bf16"):  # one set of env copies and replay rows for both precisions
                try:
                    if trainer is None:
                        trainer = PackTrainer(env, members, r, precision=p, device=dev, fill=20 if dry else 500)
                    else:
                        trainer.set_precision(p)
                    got[p] = rate(trainer.step, seconds)
                except RuntimeError as err:  # out of memory, a kernel missing: report it, go on
                    got[p] = float("nan")
                    rep.say(f"  {env} {group} R={r} {p}: {str(err).splitlines()[0]}")
                rows.append({"env": env, "group": group, "runs": r, "precision": p, "steps_per_s": got[p],
                             "members": members})
            trainer = None
            if dev.startswith("cuda"):
                torch.cuda.empty_cache()
            rep.say(f"| {env} {group} | {r} | {got['fp32']:.2f} | {r * got['fp32']:.1f} | {got['bf16']:.2f} | "
                    f"{r * got['bf16']:.1f} | {got['bf16'] / got['fp32']:.2f} |")
    rep.data["speeds"] = [{k: v for k, v in row.items() if k != "members"} for row in rows]
    return rows


def relative(a: np.ndarray, b: np.ndarray) -> float:
    """The largest difference between ``a`` and ``b`` relative to the largest magnitude in ``a``."""
    scale = float(np.max(np.abs(a))) or 1.0
    return float(np.max(np.abs(a - b))) / scale


def first_updates(members: list[MemberConfig], dev: str, precision: str, runs: int = 2) -> dict[str, float]:
    """A CPU pack and a ``dev`` pack of the same seeds fed the same replay rows: the relative differences of
    their mean |TD errors| over the first :data:`UPDATE_STEPS` update steps and of their Q values after them."""
    obs_dim, act_dim, high = 3, 1, np.ones(1)
    rng = np.random.default_rng(0)
    rows = [(rng.normal(size=(runs, obs_dim)), rng.uniform(-1, 1, (runs, act_dim)), rng.normal(size=runs),
             rng.normal(size=(runs, obs_dim)), np.zeros(runs, dtype=bool)) for _ in range(512)]
    state = torch.as_tensor(rng.normal(size=(runs, obs_dim)), dtype=torch.float32)
    tds, qs = [], []
    for device in ("cpu", dev):
        pack = EnsemblePack([members] * runs, obs_dim, act_dim, high, ["softmax_tderror"] * runs, [1e-3] * runs,
                            ["scaled"] * runs, list(range(1, runs + 1)), device, precision=precision)
        buf = ReplayBuffer(len(rows), obs_dim, act_dim, device=device, runs=runs)
        for row in rows:
            buf.add(*row)
        gens = [torch.Generator().manual_seed(r) for r in range(runs)]
        trace = []
        for _ in range(UPDATE_STEPS):
            pack.train_step(buf, gens)
            trace.append(pack.pop_mean_abs_td())
        s = state.to(device)
        tds.append(np.asarray(trace, dtype=np.float64))
        qs.append(pack.q_matrix(s, pack.propose(s)).cpu().double().numpy())
    return {"td": relative(*tds), "q": relative(*qs)}


def cross_device(rep: Report, dev: str, dry: bool) -> bool:
    """A ``dev`` pack against a CPU pack: curves of a short run and the first updates, within the tolerance."""
    ok = True
    if dev == "cpu":
        rep.say("(no CUDA here: CPU against CPU, which exercises the check and says nothing about a GPU)")
    small = MemberConfig(hidden1=16, hidden2=16, lr_actor=1e-3, lr_critic=1e-3, reward_scale=0.1,
                         observation_steps=200, replay_steps=16)
    members = [small, small.model_copy(update={"hidden1": 8}), small.model_copy(update={"tau": 0.1})]
    cfgs = [train_config(env="pendulum", steps=300 if dry else 1000, seed=s, test_interval=1) for s in (1, 2)]
    got = {d: train_runs(cfgs, [members] * 2, device=d) for d in ("cpu", dev)}
    for i, (c, g) in enumerate(zip(got["cpu"], got[dev])):
        random_phase = [e.ret for e in c.episodes if e.step <= small.observation_steps]
        same_random = bool(random_phase) and [e.ret for e in g.episodes][:len(random_phase)] == random_phase
        if not (g.tests and c.tests):  # a run that failed before its step-0 test
            ok = False
            rep.say(f"run {i}: no test point (cpu error: {c.error}; {dev} error: {g.error})")
            continue
        first = abs(g.tests[0].ret - c.tests[0].ret) / max(abs(c.tests[0].ret), 1e-12)
        fine = same_random and first <= 1e-4 and np.isfinite(g.performance) and len(g.tests) == len(c.tests)
        ok &= fine
        rep.say(f"run {i}: random-phase episodes identical: {same_random} ({len(random_phase)} episodes); "
                f"step-0 test return relative difference {first:.2e} (tolerance 1e-4); final performance "
                f"cpu {c.performance:.2f}, {dev} {g.performance:.2f} (not compared) -> {'ok' if fine else 'FAIL'}")
    rep.data["cross_device_curves_ok"] = bool(ok)
    shape = tiny(case_members("pendulum", "3good")) if dry else case_members("pendulum", "3good")
    rep.data["first_updates"] = {}
    for p, tol in TOLERANCE.items():
        d = first_updates(shape, dev, p)
        fine = d["td"] <= tol and d["q"] <= tol
        ok &= fine
        rep.data["first_updates"][p] = {**d, "tolerance": tol, "ok": fine}
        rep.say(f"first {UPDATE_STEPS} update steps, pendulum 3good shapes, {p}: mean |TD| relative difference "
                f"{d['td']:.2e}, Q after them {d['q']:.2e} (tolerance {tol:g}) -> {'ok' if fine else 'FAIL'}")
    return bool(ok)


def task_dims(env: str) -> tuple[int, int]:
    """The task's observation and action dimensions."""
    venv = make_vector(env, 1)
    try:
        return int(np.prod(venv.single_observation_space.shape)), int(np.prod(venv.single_action_space.shape))
    finally:
        venv.close()


def projections(rep: Report, rows: list[dict[str, Any]], dev: str, dry: bool) -> None:
    """The studies' projected wall time on ``dev`` (one worker process), in fp32 and in bf16."""
    cases = {env: [r for r in rows if r["env"] == env] for env, _ in CASES}
    rep.data["projections"] = {}
    if dry:
        rep.say("(dry run: tiny members and sizes; the numbers below mean nothing)")
    for name in SPECS:
        plans, runs = expand(parse_spec(find_spec(name).read_text(), name))
        by_env: dict[str, list] = defaultdict(list)
        for run in runs:
            by_env[run.env].append(run)
        total = {"fp32": 0.0, "bf16": 0.0}
        run_steps = sum(int(r.config["steps"]) for r in runs)
        parts = []
        for env, env_runs in by_env.items():
            dims = task_dims(env)
            for p in total:
                measured = [r for r in cases[env] if r["precision"] == p and np.isfinite(r["steps_per_s"])]
                fits = [r for r in measured if r["runs"] <= len(env_runs)] or measured[:1]
                if not fits:
                    total[p] = float("nan")
                    continue
                best = max(fits, key=lambda r: r["runs"] * r["steps_per_s"])
                per_step = 1.0 / (best["runs"] * best["steps_per_s"])  # seconds per run-step
                base = flop_per_step(best["members"], *dims)
                seconds = sum(int(r.config["steps"]) * per_step * flop_per_step(plans[r.ensemble].members, *dims)
                              / base for r in env_runs)
                total[p] += seconds
                if p == "fp32":
                    parts.append(f"{env}: {len(env_runs)} runs at R = {best['runs']}")
        rep.data["projections"][name] = {"runs": len(runs), "run_steps": run_steps, "fp32_hours": total["fp32"] / 3600,
                                         "bf16_hours": total["bf16"] / 3600}
        rep.say(f"{name}: {len(runs)} runs, {run_steps:,} run-steps ({'; '.join(parts)}): projected "
                f"{total['fp32'] / 3600:,.1f} h in fp32, {total['bf16'] / 3600:,.1f} h in bf16 on this {dev} "
                f"(one worker process; a projection, not a measurement)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None, help="cuda (the default where there is one) or cpu")
    ap.add_argument("--sizes", default="8,30,64,128", help="pack sizes R")
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds per speed measurement")
    ap.add_argument("--dry-run", action="store_true", help="tiny sizes on this machine: checks the script runs")
    ap.add_argument("--skip-tests", action="store_true", help="leave out the CUDA tests")
    args = ap.parse_args()
    dev = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if dev.startswith("cuda") and not torch.cuda.is_available():
        sys.exit("error: --device cuda, but torch sees no CUDA device (try --dry-run)")
    sizes = [2, 3] if args.dry_run else [int(x) for x in args.sizes.split(",")]
    seconds = 0.05 if args.dry_run else args.seconds
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as in every training process
    rep = Report()
    rep.say(f"# GPU check{' (dry run)' if args.dry_run else ''}")
    rep.say(f"machine: {machine_description(dev)}")
    rep.data.update(machine=machine_description(dev), device=dev, dry_run=args.dry_run, sizes=sizes)
    t0 = time.perf_counter()
    ok = True
    rep.section("1. CUDA tests")
    if args.skip_tests:
        rep.say("(left out: --skip-tests)")
    else:
        ok &= cuda_tests(rep)
    rep.section("2. Speed")
    rows = speeds(rep, dev, sizes, seconds, args.dry_run)
    rep.section("3. CPU against CUDA")
    ok &= cross_device(rep, dev, args.dry_run)
    rep.section("4. Projected study wall time")
    projections(rep, rows, dev, args.dry_run)
    rep.section("Result")
    rep.say(f"{'all checks passed' if ok else 'CHECKS FAILED'} in {time.perf_counter() - t0:.0f} s")
    rep.data.update(ok=bool(ok), seconds=time.perf_counter() - t0)
    rep.write(os.environ.get("OUT"))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
