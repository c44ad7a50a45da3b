"""What every command shares: one-line errors, the store for ``--db``, TOML files, option help texts."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, NoReturn

import typer

from wqe.rl.config import TrainConfig

DB_HELP = "database URL (default: $WQE_DB, else sqlite:///wqe.db)"
CKPT_EVERY_HELP = ("seconds between a run's checkpoints (default: $WQE_CHECKPOINT_SECONDS, else 600; 0: off); an "
                   "interrupted run resumes from its last one, bit for bit")
CKPT_DIR_HELP = ("folder of the runs' checkpoints (default: $WQE_CHECKPOINT_DIR, else beside the SQLite file; on a "
                 "cluster, a path every worker host shares)")
ALLOW_MODULES_HELP = ("import the env modules the spec names (env_modules, module:EnvId) that are not wqe's own: "
                      "they run as code, so only for a spec you trust")
ENV_MODULE_HELP = ("a module (outside wqe) whose tasks the workers may import, repeatable (also $WQE_ENV_MODULES=a,b); "
                   "a run that names any other fails without importing it")
PACK_HELP = ("runs of one ensemble a worker trains together in lockstep in one process (1: one at a time); "
             "each run needs its own replay buffer, e.g. 168 MB for 1M HalfCheetah steps")


def allow_worker_modules(modules: list[str]) -> None:
    """Let this command's workers import ``modules`` (added to ``$WQE_ENV_MODULES``, which the worker processes
    it starts inherit)."""
    import os

    from wqe.envs import ENV_MODULES_VAR

    if modules:
        listed = [m for m in os.environ.get(ENV_MODULES_VAR, "").split(",") if m.strip()]
        os.environ[ENV_MODULES_VAR] = ",".join(dict.fromkeys([*listed, *modules]))


def fail(message: str, code: int = 2) -> NoReturn:
    """Print a one-line error (any URL's password shown as ``***``) and exit with ``code``."""
    from wqe.store.engine import mask_urls

    typer.echo(f"error: {mask_urls(message)}", err=True)
    raise typer.Exit(code)


def field_option(name: str, **kw: Any) -> Any:
    """A ``platform train`` option whose default and help are TrainConfig's field: one source of truth."""
    f = TrainConfig.model_fields[name]
    return typer.Option(f.default, help=f.description, **kw)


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


def open_store(db: str | None, migrate: bool = False):  # noqa: ANN201
    """An engine and session factory for ``db``; one-line errors for a bad URL or an unreachable database, and
    for a bad ``WQE_LEASE_SECONDS`` or ``WQE_MAX_ATTEMPTS`` (which importing the queue does not check)."""
    from wqe.rl.config import ConfigError
    from wqe.store.engine import StoreError, check_schema, make_engine, sessions, upgrade
    from wqe.study.queue import check_settings

    try:
        check_settings()
        engine = make_engine(db)
        if migrate:
            upgrade(engine)
        else:
            check_schema(engine)
    except (StoreError, ConfigError) as err:
        fail(str(err))
    return engine, sessions(engine)


def find_study(session_factory, name: str):  # noqa: ANN001, ANN201
    """The stored study ``name``, or a one-line error listing the known ones."""
    from wqe.study.errors import QueueError
    from wqe.study.queue import get_study

    with session_factory() as s:
        try:
            return get_study(s, name)
        except QueueError as err:
            fail(str(err))


def checkpoint_options(db: str | None, folder: str | None, every: float | None):  # noqa: ANN201
    """The workers' checkpoint settings, or a one-line error."""
    from wqe.rl.config import ConfigError
    from wqe.study.worker import checkpoint_settings

    try:
        return checkpoint_settings(db, folder, every)
    except ConfigError as err:
        fail(str(err))


def worker_count(asked: int, oversubscribe: bool) -> int:
    """Worker processes to start (:func:`wqe.study.executors.worker_count`), saying so when capped."""
    from wqe.study.executors import worker_count as count

    n, cores = count(asked, oversubscribe)
    if n < asked:
        typer.echo(f"note: {asked} workers asked for, {cores} cores here: starting {cores} "
                   "(--oversubscribe to start them all)", err=True)
    return n
