"""``platform worker`` (join a queue from any host) and ``platform serve`` (the dashboard)."""

from __future__ import annotations

import os
from typing import Optional

import typer

from wqe.cli.common import (CKPT_DIR_HELP, CKPT_EVERY_HELP, DB_HELP, ENV_MODULE_HELP, PACK_HELP,
                            allow_worker_modules, checkpoint_options, fail, find_study, open_store, worker_count)


def worker(
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
    processes: int = typer.Option(1, min=1, help="worker processes on this host (capped at its cores)"),
    oversubscribe: bool = typer.Option(False, help="allow more processes than cores (e.g. GPU workers)"),
    study: Optional[str] = typer.Option(None, help="only this study (default: every study in the database)"),
    forever: bool = typer.Option(False, help="keep polling for new runs instead of exiting when the queue is empty"),
    device: str = typer.Option("cpu", help="cpu or cuda"),
    pack: int = typer.Option(8, min=1, help=PACK_HELP),
    checkpoint_every: Optional[float] = typer.Option(None, min=0, help=CKPT_EVERY_HELP),
    checkpoint_dir: Optional[str] = typer.Option(None, help=CKPT_DIR_HELP),
    env_module: list[str] = typer.Option([], "--env-module", help=ENV_MODULE_HELP),
) -> None:
    """Join the queue of a database from any host and train runs until it is empty."""
    from wqe.store.engine import database_url
    from wqe.study.pool import run_pool
    from wqe.study.worker import work
    from wqe.study.worker.signals import stop_signals_as_ctrl_c

    stop_signals_as_ctrl_c()  # docker stop, systemd, a SLURM time limit: the same graceful stop as Ctrl-C
    allow_worker_modules(env_module)
    _, session_factory = open_store(db)
    checkpoints = checkpoint_options(db, checkpoint_dir, checkpoint_every)
    ids = [find_study(session_factory, study).id] if study else None
    processes = worker_count(processes, oversubscribe)
    try:
        if processes == 1 and not forever:
            n = work(database_url(db), ids, device=device, pack=pack, checkpoints=checkpoints)
            typer.echo(f"queue empty: this worker finished {n} runs")
        elif forever:
            work(database_url(db), ids, forever=True, device=device, pack=pack, checkpoints=checkpoints)
        else:
            run_pool(database_url(db), ids, processes, device=device, pack=pack, checkpoints=checkpoints)
            typer.echo("queue empty")
    except KeyboardInterrupt:
        typer.echo("stopped: the unfinished runs went back to the queue")
        raise typer.Exit(130)


#: Extra host names the dashboard answers, comma-separated (added to ``--allowed-host``).
ALLOWED_HOSTS_ENV = "WQE_ALLOWED_HOSTS"


def serve(
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
    host: str = typer.Option("127.0.0.1", help="interface to bind (localhost unless told otherwise)"),
    port: int = typer.Option(8000, min=1, max=65535, help="port"),
    allowed_host: list[str] = typer.Option(
        [], "--allowed-host", metavar="NAME", help="a host name the dashboard answers besides the loopback names and --host "
        f"(repeatable; also ${ALLOWED_HOSTS_ENV}, comma-separated): any other Host header gets a 400"),
) -> None:
    """Serve the dashboard (read-only on the database) at http://HOST:PORT."""
    import uvicorn

    from wqe.store.engine import StoreError, check_schema, make_engine
    from wqe.web.app import create_app
    from wqe.web.guard import is_loopback

    names = [host, *allowed_host, *(h.strip() for h in os.environ.get(ALLOWED_HOSTS_ENV, "").split(",") if h.strip())]
    try:
        check_schema(make_engine(db, read_only=True))
        application = create_app(db, allowed_hosts=names)
    except StoreError as err:
        fail(str(err))
    if not is_loopback(host):
        typer.echo(f"warning: serving on {host}, not loopback: anyone who can reach this port reads every study "
                   "in the database (no login); it answers only the loopback names and --allowed-host names",
                   err=True)
    typer.echo(f"wqe dashboard at http://{host}:{port}/ (OpenAPI at /openapi.json)")
    uvicorn.run(application, host=host, port=port, log_level="warning")
