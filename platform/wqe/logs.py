"""Logging setup, one place for every process: the CLI, spawned workers and Ray actors.

The package logs to stderr in one format; the CLI's live tables and progress bars stay on stdout. A spawned
process starts with no logging set up, so the CLI puts its level in ``WQE_LOG_LEVEL`` and each worker process
calls :func:`configure_from_env` first.
"""

from __future__ import annotations

import logging
import os
import sys

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(process)d]: %(message)s"
LEVEL_VARIABLE = "WQE_LOG_LEVEL"


def configure_logging(level: str) -> None:
    """Send the package's log lines to stderr at ``level`` (debug, info, warning, error) in one format."""
    logging.basicConfig(level=getattr(logging, level.upper()), format=LOG_FORMAT, stream=sys.stderr, force=True)


def export_level(level: str) -> None:
    """Set ``level`` here and hand it to the processes this one spawns (they read ``WQE_LOG_LEVEL``)."""
    os.environ[LEVEL_VARIABLE] = level.lower()
    configure_logging(level)


def configure_from_env() -> None:
    """In a spawned worker process: use the parent's level and format, if the parent set one."""
    level = os.environ.get(LEVEL_VARIABLE)
    if level:
        configure_logging(level)
