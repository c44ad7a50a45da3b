"""Checkpoint files of single runs: written atomically, checked on reading, one file per run.

A checkpoint holds one run's whole training state at a step boundary (its format: ``wqe.rl.state``): its
networks, targets, Adam moments, W, replay buffer, every random stream, its env copies' states and its curves
so far. A run's state is separable from its pack-mates', so a run resumes bit-exactly in whatever pack it
lands in next.

File layout: a magic line, the SHA-256 of the payload in hex, a newline, then the payload (``torch.save`` of
the state). A file that is cut short, altered, or of another format fails the check and is reported in one
line (:class:`CheckpointError`); the caller then restarts the run clean. Files are written to a temporary
name in the same folder, flushed to disk, and renamed over the old one (``os.replace`` is atomic on POSIX),
so a kill at any moment leaves either the old checkpoint or the new one, never half of one.

The payload is unpickled when read: a checkpoint folder is trusted as much as the database is.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

MAGIC = b"WQE-CHECKPOINT 1\n"
log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A checkpoint file cannot be used (missing parts, a failed check, another format); one line."""


def write(path: str | os.PathLike, state: dict[str, Any]) -> int:
    """Write ``state`` to ``path`` atomically (temporary file, fsync, rename); returns the bytes written."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    digest = hashlib.sha256(payload).hexdigest().encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(MAGIC + digest + b"\n")
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # the rename itself is durable once the folder is synced
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass  # some file systems do not sync folders; the rename is still atomic
    return len(MAGIC) + len(digest) + 1 + len(payload)


def read(path: str | os.PathLike) -> dict[str, Any]:
    """The state in ``path``; :class:`CheckpointError` if the file fails its check or does not load."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise CheckpointError(f"checkpoint {path} cannot be read: {err.strerror or err}") from None
    head = len(MAGIC) + 64 + 1
    if not data.startswith(MAGIC) or len(data) < head or data[head - 1:head] != b"\n":
        raise CheckpointError(f"checkpoint {path} is not a wqe checkpoint (or its header is damaged)")
    payload = data[head:]
    if hashlib.sha256(payload).hexdigest().encode() != data[len(MAGIC):head - 1]:
        raise CheckpointError(f"checkpoint {path} is corrupt: its checksum does not match "
                              f"({len(payload)} bytes of payload)")
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - a file that passed the check but does not load
        raise CheckpointError(f"checkpoint {path} does not load: {type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds no run state")
    return state


class RunCheckpoint:
    """One run's checkpoint file: :meth:`load` (None, with a logged warning, if it is missing or unusable),
    :meth:`save`, :meth:`remove`."""

    def __init__(self, path: str | os.PathLike, label: str = "run") -> None:
        self.path, self.label = Path(path), label

    def load(self, identity: str | None = None) -> dict[str, Any] | None:
        """The saved state, or None if there is none; a corrupt file, or one of another run (``identity``
        differs), is reported as a warning and counts as none (the run restarts clean)."""
        if not self.path.exists():
            return None
        try:
            state = read(self.path)
        except CheckpointError as err:
            log.warning("%s: %s; restarting it from step 0", self.label, err)
            return None
        if identity is not None and state.get("identity") != identity:
            log.warning("%s: checkpoint %s belongs to another run configuration; restarting it from step 0",
                        self.label, self.path)
            return None
        return state

    def save(self, state: dict[str, Any]) -> int:
        """Write the state atomically; returns its size in bytes."""
        return write(self.path, state)

    def remove(self) -> None:
        """Delete the file (the run is over), and any temporary file a killed write left; missing is fine."""
        self.path.unlink(missing_ok=True)
        for tmp in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            tmp.unlink(missing_ok=True)
