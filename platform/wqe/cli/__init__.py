"""The ``platform`` command line: a thin layer. Each command parses its options, calls one function of the
layer below, and prints; rendering helpers are apart (:mod:`.render`).

- :mod:`.train`: ``platform train`` (one ensemble, without the store)
- :mod:`.catalog`: ``platform envs``, ``platform presets``
- :mod:`.study`: ``platform study ...`` and ``platform db upgrade``
- :mod:`.serve`: ``platform worker``, ``platform serve``
- :mod:`.common`: one-line errors, the store for ``--db``, TOML files, shared option help
"""

from __future__ import annotations

import re
import sys
from typing import Literal

import typer

from wqe.cli import catalog, serve, study, train

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="wqe: Online Weighted Q-Ensembles of DDPG members, and studies of them.")


@app.callback()
def _configure(log_level: Literal["debug", "info", "warning", "error"] = typer.Option(
        "warning", "--log-level", envvar="WQE_LOG_LEVEL", case_sensitive=False,
        help="what the package logs to stderr (info: claims, retries, reaped runs, lost leases)")) -> None:
    """Set up logging once for every command (worker processes inherit WQE_LOG_LEVEL)."""
    from wqe.logs import export_level

    export_level(log_level)


app.command()(train.train)
app.command()(catalog.envs)
app.command("presets")(catalog.list_presets)
app.add_typer(study.study_app, name="study")
app.add_typer(study.db_app, name="db")
app.command()(serve.worker)
app.command()(serve.serve)


def usage_error_line(err: Exception) -> str:
    """A click usage error as one line; an unknown name from a vocabulary says which names exist."""
    msg = " ".join(err.format_message().split()) if hasattr(err, "format_message") else str(err)
    m = re.match(r"Invalid value for '--([\w-]+)'(?: / '[^']*')?: (?:Value error, )?'(.*)' is not one of (.*?)\.?$", msg)
    if m:
        return f"unknown {m.group(1)} {m.group(2)!r}: choose one of {m.group(3)}"
    return msg


def main() -> None:
    """Entry point of the ``platform`` console command: every usage error is one line and exit code 2."""
    try:  # typer vendors click since 0.2x; older ones use click itself
        from typer._click.exceptions import UsageError
    except ImportError:  # pragma: no cover
        from click.exceptions import UsageError

    try:
        code = app(standalone_mode=False)
    except UsageError as err:
        typer.echo(f"error: {usage_error_line(err)}", err=True)
        sys.exit(2)
    except typer.Exit as err:
        sys.exit(err.exit_code)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(1)
    sys.exit(code if isinstance(code, int) else 0)
