"""Where a worker's runs keep their checkpoints, and how often they write them."""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from sqlalchemy.engine import make_url

from wqe.rl.checkpoint import RunCheckpoint
from wqe.rl.config import ConfigError
from wqe.store.engine import database_url

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CheckpointSettings:
    """Where a worker's runs keep their checkpoints and how often they write them (``folder`` None: off)."""

    folder: str | None
    every_s: float

    def file(self, run_id: int, scope: str, key: bytes | None) -> RunCheckpoint | None:
        """Run ``run_id``'s checkpoint file in its study's subfolder ``scope``, authenticated with its study's
        ``key`` (:func:`checkpoint_key`); None when checkpoints are off, or there is no key."""
        if self.folder is None:
            return None
        key = checkpoint_key(key)
        if key is None:
            log.warning("run %d: its study has no checkpoint key (set %s): it keeps no checkpoint", run_id, KEY_VAR)
            return None
        return RunCheckpoint(Path(self.folder) / scope / f"run-{run_id}.ckpt", label=f"run {run_id}", key=key,
                             scope=scope, run=run_id)


#: A key for every study's checkpoints instead of each study's own (every worker host must set the same).
KEY_VAR = "WQE_CHECKPOINT_KEY"


def checkpoint_key(stored: bytes | None) -> bytes | None:
    """The key a study's checkpoint files are authenticated with: ``$WQE_CHECKPOINT_KEY`` if set, else the
    study's own (``wqe_studies.checkpoint_key``). Never logged."""
    override = os.environ.get(KEY_VAR)
    return override.encode() if override else stored


def checkpoint_scope(study: str, created_at: datetime) -> str:
    """The subfolder of a study's checkpoints: its name and creation time digested, so that databases sharing
    one folder (a cluster path, a recreated SQLite file) never read or remove each other's files."""
    aware = created_at if created_at.tzinfo else created_at.replace(tzinfo=timezone.utc)  # stored as UTC
    stamp = aware.astimezone(timezone.utc).isoformat()
    return "study-" + hashlib.sha256(f"{study}\n{stamp}".encode()).hexdigest()[:16]


def default_checkpoint_folder(url: str | None) -> str | None:
    """Beside an SQLite file (``wqe.db`` -> ``wqe.db.checkpoints/``); for a server database a folder of this
    host's cache, named after the database (set a shared path on a cluster); None for an in-memory SQLite."""
    parsed = make_url(database_url(url))
    if parsed.get_backend_name() == "sqlite":
        db = parsed.database
        if not db or db == ":memory:" or db.startswith("file:"):
            return None
        return str(Path(db).expanduser().resolve().with_name(Path(db).name + ".checkpoints"))
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    name = "-".join(str(x) for x in (parsed.get_backend_name(), parsed.host or "local", parsed.port or "",
                                      parsed.database or "") if x != "")
    return str(cache / "wqe" / "checkpoints" / name.replace("/", "_"))


def checkpoint_folder(url: str | None, folder: str | None = None) -> str | None:
    """The checkpoint folder of a database: ``folder``, else ``WQE_CHECKPOINT_DIR``, else
    :func:`default_checkpoint_folder`."""
    return folder or os.environ.get("WQE_CHECKPOINT_DIR") or default_checkpoint_folder(url)


def checkpoint_settings(url: str | None, folder: str | None = None, every_s: float | None = None) -> CheckpointSettings:
    """The settings a worker uses: the arguments, else ``WQE_CHECKPOINT_DIR`` / ``WQE_CHECKPOINT_SECONDS``,
    else :func:`default_checkpoint_folder` and every 600 s. An interval of 0 turns checkpoints off."""
    from wqe.rl.trainer import CHECKPOINT_SECONDS  # torch is imported only by a process that trains

    if every_s is None:
        raw = os.environ.get("WQE_CHECKPOINT_SECONDS")
        try:
            every_s = float(raw) if raw else CHECKPOINT_SECONDS
        except ValueError:
            raise ConfigError(f"WQE_CHECKPOINT_SECONDS={raw!r} is not a number of seconds") from None
    if not every_s >= 0:
        raise ConfigError(f"the checkpoint interval must be 0 (off) or more seconds, got {every_s}")
    folder = checkpoint_folder(url, folder)
    return CheckpointSettings(folder if every_s > 0 else None, float(every_s))
