"""``platform envs`` and ``platform presets``: what tasks and member groups there are."""

from __future__ import annotations

from typing import Optional

import typer

from wqe.cli.common import fail


def envs() -> None:
    """List the paper's tasks and their aliases (any gymnasium task with a Box action space runs too)."""
    from wqe.envs import ENVS

    notes = {"cartpole": "GRL's dynamics, as the paper ran them", "cartpole-corrected": "textbook physics"}
    for env_id, info in ENVS.items():
        note = f"  ({notes[info.key]})" if info.key in notes else ""
        typer.echo(f"{env_id:<32} alias {info.key:<18} episode {info.episode_steps} steps{note}")
    typer.echo("any other gymnasium id with a Box action space also runs (e.g. Hopper-v5, Walker2d-v5, "
               "InvertedPendulum-v5), and a task of your own as module:EnvId or with --env-module")


def list_presets(env: Optional[str] = typer.Option(None, help="show the groups a run of this task can use, "
                                                   "and which one platform train uses by default"),
                 env_module: list[str] = typer.Option([], "--env-module", help="a module that registers the task"),
                 seed: int = typer.Option(0, help="the seed of the random group's draw"),
                 size: int = typer.Option(4, min=1, max=64, help="members of the random group")) -> None:
    """List the paper's preset member groups per env, or what a given task would use."""
    if env is not None:
        _task_groups(env, tuple(env_module), seed, size)
        return
    from wqe.rl import presets

    for env_key in presets.preset_envs():
        if env_key in presets.PRESETS_OF:
            typer.echo(f"{env_key}: the {presets.PRESETS_OF[env_key]} groups")
            continue
        for name in presets.GROUP_NAMES:
            typer.echo(f"{env_key} {name}:")
            for m in presets.group(env_key, name):
                typer.echo(f"    [{m.role or '-':>4}] {m.short()}")


def _task_groups(env: str, env_modules: tuple[str, ...], seed: int, size: int) -> None:
    """The groups a run of ``env`` can use, with their members; the default one marked."""
    from wqe.envs import action_half_range, resolve_env
    from wqe.rl import presets
    from wqe.study.sampling import members_for

    try:
        key = resolve_env(env, env_modules).key
        half = action_half_range(env, env_modules)
    except ValueError as err:
        fail(str(err))
    default = members_for(key)[0]
    names = (presets.GROUP_NAMES if key in presets.preset_envs() else ()) + presets.GENERIC_GROUPS
    for name in names:
        label = f"random, {size} members drawn from Table 1 with seed {seed}" if name == "random" else name
        typer.echo(f"{key} {label}{'  (platform train default)' if name == default else ''}:")
        for m in members_for(key, name, seed, size, half)[1]:
            units = "" if m.noise_units == "action" else " half-ranges"  # TD3's and SAC's default
            typer.echo(f"    [{m.role or '-':>4}] {m.short()} tau{m.tau:g} ou_sigma{m.ou_sigma:g}{units}")
