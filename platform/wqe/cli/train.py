"""``platform train``: one ensemble (or several seeds of it in lockstep), without the store."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal, Optional

import typer

from wqe.cli.common import fail, field_option, members_from_toml
from wqe.vocab import Mode, PrecisionName, Strategy

GROUP_HELP = ("member group: a paper preset (3good, 1good1bad, 1good2bad, 1good3bad, 1good7bad, best_single), or "
              "for any task random (--size members drawn from Table 1 with --seed), modern or paper-good; default "
              "1good3bad where the task has presets, else modern (platform presets --env ENV shows them)")
LAYOUT_HELP = ("group: one stacked program per member architecture; pad: ReLU members of one schedule zero-padded "
               "into one (exact, sometimes faster)")


def train(
    env: str = field_option("env"),
    env_module: list[str] = typer.Option([], "--env-module", help="a module to import first, which registers "
                                         "your own task with gymnasium (repeatable)"),
    group: Optional[str] = typer.Option(None, help=GROUP_HELP),
    size: int = typer.Option(4, min=1, max=64, help="members of --group random"),
    members: Optional[Path] = typer.Option(None, help="TOML file with \\[\\[members]] tables, instead of --group"),
    aggregation: Strategy = field_option("aggregation"),
    mode: Mode = field_option("mode"),
    steps: int = field_option("steps", min=1),
    seed: int = field_option("seed", min=0),
    seeds: int = typer.Option(1, min=1, help="train this many seeds (seed, seed+1, ...) in lockstep in this process"),
    layout: Literal["group", "pad"] = typer.Option("group", help=LAYOUT_HELP),
    test_interval: int = field_option("test_interval", min=1),
    test_steps: Optional[int] = field_option("test_steps", min=1),
    vector_env: Literal["sync", "async"] = field_option("vector_env"),
    precision: PrecisionName = field_option("precision"),
    metric_window: int = field_option("metric_window", min=1),
    td_units: Literal["scaled", "env"] = field_option("td_units"),
    weight_lr: float = field_option("weight_lr"),
    member_epsilon: float = field_option("member_epsilon", min=0.0, max=1.0),
    random_start: bool = typer.Option(False, help="pendulum: uniform random training starts, as GRL trains "
                                      "(test episodes always start hanging down)"),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    threads: int = typer.Option(1, help="torch CPU threads (1 keeps runs reproducible and parallel-friendly)"),
    out: Optional[Path] = typer.Option(None, help="write curves, W trace and action counts as JSON here"),
    progress: bool = typer.Option(True, help="show a progress bar"),
) -> None:
    """Train one ensemble (or several seeds of it in lockstep) and print the final performance."""
    import torch

    from wqe.rl.config import ConfigError, train_config

    try:
        cfg = train_config(env=env, env_modules=tuple(env_module), aggregation=aggregation, mode=mode, steps=steps,
                           seed=seed, test_interval=test_interval, test_steps=test_steps, metric_window=metric_window,
                           td_units=td_units, weight_lr=weight_lr, member_epsilon=member_epsilon,
                           vector_env=vector_env, precision=precision,
                           env_options={"random_start": True} if random_start else {})
    except (ConfigError, ValueError) as err:
        fail(str(err))
    member_list = _members(cfg, members, group, seed, size, random_start)
    if threads < 1:
        fail("--threads must be at least 1")
    cfgs = [cfg.model_copy(update={"seed": seed + k}) for k in range(seeds)]
    torch.set_num_threads(threads)
    results = _train_with_progress(cfgs, member_list, device, layout, progress)
    _print_results(cfgs, results)
    if out is not None:
        data = results[0].to_dict() if seeds == 1 else {"runs": [r.to_dict() for r in results]}
        out.write_text(json.dumps(data, indent=1))
        typer.echo(f"wrote {out}")
    if any(r.error is not None for r in results):
        raise typer.Exit(1)


def _members(cfg, members: Optional[Path], group: Optional[str], seed: int, size: int,  # noqa: ANN001
             random_start: bool) -> list:
    """The members to train: a TOML file's, or a group of the task's (one-line errors for a task that cannot
    be made or has spaces wqe does not support)."""
    from wqe.envs import half_range, make_env, resolve_env
    from wqe.study.sampling import members_for

    info = resolve_env(cfg.env, cfg.env_modules)
    if random_start and info.key != "pendulum":
        fail("--random-start is an option of the pendulum swing-up only")
    try:
        probe = make_env(cfg.env, cfg.env_modules, **cfg.env_options)
    except ValueError as err:
        fail(str(err))
    half = half_range(probe.action_space)  # scales a generic group's noise; the probe is made once
    probe.close()
    if members is not None:
        return members_from_toml(members)
    try:
        group, member_list = members_for(info.key, group, seed, size, half)
    except ValueError as err:
        fail(str(err))
    typer.echo(f"members: group {group} ({len(member_list)} member{'' if len(member_list) == 1 else 's'})")
    return member_list


def _train_with_progress(cfgs: list, member_list: list, device: str, layout: str, progress: bool) -> list:
    """Train the seeds as one pack under a progress bar (the first run's progress stands for the pack: its runs
    move in lockstep)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from wqe.rl.records import Callback
    from wqe.rl.trainer import train_runs

    total = cfgs[0].steps
    columns = [TextColumn("ep {task.fields[ep]:>5}"), BarColumn(), TextColumn("{task.completed:>8.0f}/{task.total:.0f} steps"),
               TextColumn("test {task.fields[test]:>10}"), TextColumn("{task.fields[sps]:>6} steps/s"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("train", total=total, ep=0, test="-", sps="-")

        class Reporter(Callback):
            def on_episode(self, rec: Any) -> None:
                sps = rec.step / max(bar.tasks[0].elapsed or 1e-9, 1e-9)
                bar.update(task, completed=min(rec.step, total), ep=rec.episode, sps=f"{sps:.0f}")

            def on_test(self, point: Any) -> None:
                bar.update(task, test=f"{point.ret:.1f}")

        try:
            return train_runs(cfgs, [member_list] * len(cfgs), device=device,
                              callbacks=[Reporter()] + [None] * (len(cfgs) - 1), layout=layout)
        except ValueError as err:
            fail(str(err))


def _print_results(cfgs: list, results: list) -> None:
    """Each seed's performance and final W (or its error), and the mean over seeds with its 95% CI."""
    seeds = len(cfgs)
    if cfgs[0].precision == "auto":  # what the machine chose: the results depend on it
        typer.echo(f"precision auto: {results[0].precision} on this machine")
    for c, result in zip(cfgs, results):
        prefix = f"seed {c.seed}: " if seeds > 1 else ""
        if result.error is not None:
            typer.echo(f"{prefix}failed after {result.steps} steps: {result.error}", err=True)
            continue
        typer.echo(f"{prefix}performance (mean of last {c.metric_window} test returns): {result.performance:.3f}")
        typer.echo(f"{prefix}final W: {', '.join(f'{w:.3f}' for w in result.tests[-1].weights)}")
    if seeds > 1 and all(r.error is None for r in results):
        from wqe.analysis.stats import mean_ci

        est = mean_ci([r.performance for r in results])
        typer.echo(f"mean over {seeds} seeds: {est.mean:.3f} (95% CI {est.ci_low:.3f} to {est.ci_high:.3f})")
