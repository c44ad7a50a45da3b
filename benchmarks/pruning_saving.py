"""The compute a pruner saves inside a pack: its pruned trials leave the pack's compute at once.

Usage: python benchmarks/pruning_saving.py [--spec pendulum-tuning] [--runs 8] [--pruned 4] [--steps 2000]
       [--at 0.25]
Draws ``--runs`` single-member trials from the spec's tuned space (as its tuners' first, random trials are;
each trains as a one-member ensemble, with one minibatch for all so that they share one pack as the workers
would pack them), trains them as one pack of ``--steps`` steps with a callback that prunes ``--pruned`` of them
at the first test from ``--at`` of the steps, twice: as it was before (``keep_stopped``: pruned runs are stepped
and updated until the pack ends) and as the trainer does now (they leave the pack). Prints the process CPU time
of each (``time.process_time``), their ratio, and the share of run-steps left (the ratio if every run-step cost
the same; acting, tests and the observation phase do not shrink as much). The runs' test points are checked to
be identical both ways. Timings on a busy machine mean little: run it alone.
"""

from __future__ import annotations

import argparse
import time

import torch

from wqe.rl.config import train_config
from wqe.rl.trainer import train_runs
from wqe.study.sampling import sample_members
from wqe.study.spec import find_spec, parse_spec


class PruneAt:
    """Stops its run at its first test point from ``step`` on (a pruner's verdict)."""

    def __init__(self, step: int) -> None:
        self.step, self.stop_run = step, False

    def on_episode(self, rec) -> None:  # noqa: ANN001
        """Nothing to do after a training episode."""

    def on_test(self, point) -> None:  # noqa: ANN001
        """Prune once the test point is at or past ``step``."""
        self.stop_run = self.stop_run or point.step >= self.step


def timed(cfgs: list, members: list, prune_at: int, pruned: int, keep_stopped: bool) -> tuple[float, list]:
    """CPU seconds of one pack whose first ``pruned`` runs are pruned at ``prune_at``, and its results."""
    callbacks = [PruneAt(prune_at) if i < pruned else None for i in range(len(cfgs))]
    t0 = time.process_time()
    results = train_runs(cfgs, members, device="cpu", callbacks=callbacks, keep_stopped=keep_stopped)
    return time.process_time() - t0, results


def main() -> None:
    """Time the pack both ways and print the ratio."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default="pendulum-tuning")
    ap.add_argument("--runs", type=int, default=8, help="trials in the pack")
    ap.add_argument("--pruned", type=int, default=4, help="trials the callback prunes")
    ap.add_argument("--steps", type=int, default=2000, help="training steps of the pack")
    ap.add_argument("--at", type=float, default=0.25, help="share of the steps after which they are pruned")
    args = ap.parse_args()
    if not 0 < args.pruned < args.runs or not 0 < args.at < 1:
        raise SystemExit("error: --pruned must be between 0 and --runs, and --at between 0 and 1 (exclusive)")
    torch.set_num_threads(1)  # as a worker process trains
    spec = parse_spec(find_spec(args.spec).read_text())
    env = spec.envs[0]
    drawn = sample_members(args.runs, "random", 12345, spec.members.space)
    members = [[m.model_copy(update={"minibatch": drawn[0].minibatch})] for m in drawn]
    # A trial trains as a one-member ensemble (its aggregation does nothing with one member).
    cfgs = [train_config(env=env, steps=args.steps, seed=s, aggregation="softmax_tderror",
                         test_interval=spec.test_interval, metric_window=spec.metric_window,
                         env_options=spec.env_options.get(env, {}))
            for s in range(args.runs)]
    prune_at = int(args.steps * args.at)
    before, old = timed(cfgs, members, prune_at, args.pruned, keep_stopped=True)
    now, new = timed(cfgs, members, prune_at, args.pruned, keep_stopped=False)
    assert [repr(r.tests) for r in new] == [repr(r.tests) for r in old], "the runs differ"
    stopped = [r.pruned_at for r in new[:args.pruned]]
    if None in stopped:
        raise SystemExit(f"error: no test point between step {prune_at} and the end: raise --steps or lower --at")
    left = (sum(stopped) + (args.runs - args.pruned) * args.steps) / (args.runs * args.steps)
    print(f"{args.spec}: {env}, a pack of {args.runs} trials of {args.steps} steps, {args.pruned} pruned at steps "
          f"{stopped}; torch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}")
    print(f"  CPU seconds: pruned runs kept to the end {before:.1f}, pruned runs leave {now:.1f}; "
          f"ratio {now / before:.3f} (run-steps left: {left:.3f})")


if __name__ == "__main__":
    main()
