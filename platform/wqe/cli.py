"""The ``platform`` command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="wqe: Online Weighted Q-Ensembles of DDPG members, and studies of them.")


def fail(message: str, code: int = 2) -> None:
    """Print a one-line error and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def load_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning I/O and syntax problems into one-line errors."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        fail(f"{path}: no such file")
    except tomllib.TOMLDecodeError as err:
        fail(f"{path}: not valid TOML: {err}")
    return {}


def members_from_toml(path: Path) -> list:
    """Members from a TOML file: ``[defaults]`` (optional) merged into each ``[[members]]`` table."""
    from wqe.rl.config import ConfigError, member_from_dict

    data = load_toml(path)
    unknown = set(data) - {"members", "defaults"}
    if unknown:
        fail(f"{path}: unknown top-level key(s) {', '.join(sorted(unknown))}: expected [defaults] and [[members]]")
    rows = data.get("members")
    if not isinstance(rows, list) or not rows:
        fail(f"{path}: needs at least one [[members]] table")
    defaults = data.get("defaults", {})
    try:
        return [member_from_dict({**defaults, **row}, f"{path}: member {i}") for i, row in enumerate(rows)]
    except ConfigError as err:
        fail(str(err))
    return []


@app.command()
def train(
    env: str = typer.Option("wqe/PendulumSwingup-v0", help="task id or alias (pendulum, cartpole, swimmer, halfcheetah)"),
    group: str = typer.Option("1good3bad", help="preset member group (3good, 1good1bad, 1good3bad, 1good7bad, best_single)"),
    members: Optional[Path] = typer.Option(None, help="TOML file with [[members]] tables, instead of --group"),
    aggregation: str = typer.Option("softmax_tderror", help="average, softmax_average, tderror or softmax_tderror"),
    mode: str = typer.Option("online", help="online or alternate"),
    steps: int = typer.Option(20_000, help="training environment steps"),
    seed: int = typer.Option(0, help="seed of every random stream"),
    test_interval: int = typer.Option(10, help="training episodes between greedy test episodes"),
    metric_window: int = typer.Option(20, help="last test returns averaged into the performance"),
    td_units: str = typer.Option("scaled", help="TD errors for W: scaled (paper) or env (divided by reward scale)"),
    weight_lr: float = typer.Option(1e-4, help="Adam learning rate of the critic weights W_raw (Eq. 6)"),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    threads: int = typer.Option(1, help="torch CPU threads (1 keeps runs reproducible and parallel-friendly)"),
    out: Optional[Path] = typer.Option(None, help="write curves, W trace and action counts as JSON here"),
    progress: bool = typer.Option(True, help="show a progress bar"),
) -> None:
    """Train one ensemble and print its final performance."""
    import torch

    from wqe.envs import resolve_env
    from wqe.rl import presets
    from wqe.rl.config import ConfigError, train_config
    from wqe.rl.trainer import train as run_training

    try:
        cfg = train_config(env=env, aggregation=aggregation, mode=mode, steps=steps, seed=seed,
                           test_interval=test_interval, metric_window=metric_window, td_units=td_units,
                           weight_lr=weight_lr)
    except (ConfigError, ValueError) as err:
        fail(str(err))
    if members is not None:
        member_list = members_from_toml(members)
    else:
        try:
            member_list = presets.group(resolve_env(cfg.env).key, group)
        except ValueError as err:
            fail(str(err))
    if threads < 1:
        fail("--threads must be at least 1")
    torch.set_num_threads(threads)

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = [TextColumn("ep {task.fields[ep]:>5}"), BarColumn(), TextColumn("{task.completed:>8.0f}/{task.total:.0f} steps"),
               TextColumn("test {task.fields[test]:>10}"), TextColumn("{task.fields[sps]:>6} steps/s"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("train", total=cfg.steps, ep=0, test="-", sps="-")

        class Reporter:
            def on_episode(self, rec: Any) -> None:
                sps = rec.step / max(bar.tasks[0].elapsed or 1e-9, 1e-9)
                bar.update(task, completed=min(rec.step, cfg.steps), ep=rec.episode, sps=f"{sps:.0f}")

            def on_test(self, point: Any) -> None:
                bar.update(task, test=f"{point.ret:.1f}")

        try:
            result = run_training(cfg, member_list, device=device, callback=Reporter())
        except ValueError as err:
            fail(str(err))
    typer.echo(f"performance (mean of last {cfg.metric_window} test returns): {result.performance:.3f}")
    typer.echo(f"final W: {', '.join(f'{w:.3f}' for w in result.tests[-1].weights)}")
    if out is not None:
        out.write_text(json.dumps(result.to_dict(), indent=1))
        typer.echo(f"wrote {out}")


@app.command()
def envs() -> None:
    """List the tasks and their aliases."""
    from wqe.envs import ENVS

    for env_id, info in ENVS.items():
        typer.echo(f"{env_id:<26} alias {info.key:<12} episode {info.episode_steps} steps")


@app.command("presets")
def list_presets() -> None:
    """List the paper's preset member groups per env."""
    from wqe.rl import presets

    for env_key in presets.preset_envs():
        for name in presets.GROUP_NAMES:
            typer.echo(f"{env_key} {name}:")
            for m in presets.group(env_key, name):
                typer.echo(f"    [{m.role or '-':>4}] {m.short()}")


def main() -> None:
    """Entry point of the ``platform`` console command."""
    app()


if __name__ == "__main__":
    main()
