"""Checkpoint files no live run owns (``platform db gc``): runs that failed or ended without removing theirs, and
the folders of studies deleted from the database or recreated under a new creation time.

Only checkpoint files by their names (``run-ID.ckpt`` and the temporary files of their atomic writes) in study
folders by their names (``study-`` and 16 hex digits) directly inside the checkpoint root are ever removed, and
a study folder only once it is empty; symlinks are never followed, and anything else is left alone. The folder
is listed before the database is read, so a run or study that appears meanwhile is never mistaken for an
orphan.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.store.models import Run, Study
from wqe.study.worker.settings import checkpoint_scope
from wqe.vocab import RunStatus

STUDY_FOLDER = re.compile(r"study-[0-9a-f]{16}")
#: A run's checkpoint, or a temporary file of its atomic write (``rl/checkpoint.py``: ``.run-ID.ckpt.*.tmp``).
RUN_FILE = re.compile(r"run-(\d+)\.ckpt|\.run-(\d+)\.ckpt\.[A-Za-z0-9_]+\.tmp")
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Leftover:
    """A file (with its size) or an emptied study folder (size 0) that no live run owns."""

    path: Path
    size: int
    folder: bool = False


def _scan(root: Path) -> dict[str, tuple[list[tuple[Path, int]], bool]]:
    # Each study folder's checkpoint files (path, run id), and whether it holds anything else too.
    found: dict[str, tuple[list[tuple[Path, int]], bool]] = {}
    with os.scandir(root) as top:
        for entry in top:
            if not (STUDY_FOLDER.fullmatch(entry.name) and entry.is_dir(follow_symlinks=False)):
                continue
            files, other = [], False
            with os.scandir(entry.path) as inner:
                for f in inner:
                    m = RUN_FILE.fullmatch(f.name)
                    if m and f.is_file(follow_symlinks=False):
                        files.append((Path(f.path), int(m.group(1) or m.group(2))))
                    else:
                        other = True
            found[entry.name] = (files, other)
    return found


def _owners(session: Session) -> tuple[set[str], dict[str, set[int]]]:
    # The scopes of the studies in the database, and each scope's live (pending or running) run ids.
    scopes = {i: checkpoint_scope(n, c) for i, n, c in session.execute(select(Study.id, Study.name, Study.created_at))}
    live: dict[str, set[int]] = {}
    for run_id, study_id in session.execute(select(Run.id, Run.study_id).where(
            Run.status.in_([RunStatus.pending, RunStatus.running]))):
        live.setdefault(scopes[study_id], set()).add(run_id)
    return set(scopes.values()), live


def collect(session_factory: Callable[[], Session], folder: str | os.PathLike, dry_run: bool = False,
            keep_unknown: bool = False) -> list[Leftover]:
    """Remove (``dry_run``: only list) the checkpoint files in ``folder`` that no pending or running run of this
    database owns, and the study folders that this leaves empty; returns what was (or would be) removed.
    ``keep_unknown`` keeps the folders of studies this database does not hold (a folder shared with others)."""
    root = Path(folder)
    if not root.is_dir():
        return []
    found = _scan(root)  # before the database: whatever appears after this is not ours to judge
    with session_factory() as s:
        known, live = _owners(s)
    removed: list[Leftover] = []
    for scope, (files, other) in sorted(found.items()):
        if scope not in known and keep_unknown:
            continue
        owned = live.get(scope, set())
        for path, run_id in sorted(files):
            if run_id in owned:
                continue
            try:
                size = path.lstat().st_size
                if not dry_run:
                    path.unlink()
            except FileNotFoundError:
                continue  # its run ended and removed it meanwhile
            removed.append(Leftover(path, size))
        # A study with live runs keeps its folder: a worker may be about to write into it.
        if not other and not owned:
            try:
                if not dry_run:
                    (root / scope).rmdir()
                removed.append(Leftover(root / scope, 0, folder=True))
            except OSError as err:
                log.warning("%s: not removed: %s", root / scope, err.strerror or err)
    return removed
