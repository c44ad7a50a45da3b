"""Checkpoint files of single runs: written atomically, authenticated before they are read, one file per run.

A checkpoint holds one run's whole training state at a step boundary (its format: ``wqe.rl.state``): its
networks, targets, Adam moments, W, replay buffer, every random stream, its env copies' states and its curves
so far. A run's state is separable from its pack-mates', so a run resumes bit-exactly in whatever pack it
lands in next.

File layout: a magic line; a plain JSON header on one line (the file format, the run's scope and id, its
identity, the step and the payload's length); the HMAC-SHA256 of magic, header and payload in hex, keyed by a
secret the checkpoint folder does not hold (a study's keeps it in the database); a newline; then the payload
(``torch.save`` of the state). The payload is pickled, so unpickling it runs whatever it names: a file is
unpickled only once its HMAC matches (``hmac.compare_digest``), so only a holder of the key can make one that
loads. A file of another run (its header says so) is refused without reading its payload; a file or folder
that another user owns or may write is refused too. Each failure is one line (:class:`CheckpointError`); the
caller then restarts the run clean. Files are written to a temporary name in the same folder (created 0700),
flushed to disk, and renamed over the old one (``os.replace`` is atomic on POSIX), so a kill at any moment
leaves either the old checkpoint or the new one, never half of one.
"""

from __future__ import annotations

import hashlib
import hmac
import io
import json
import logging
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

import torch

MAGIC = b"WQE-CHECKPOINT 2\n"
#: The file format (the header's ``format``); a file of format 1 (a plain SHA-256, no HMAC) is refused.
FILE_FORMAT = 2
#: The most bytes a header line may take (a longer one is not a wqe checkpoint).
MAX_HEADER = 4096
log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A checkpoint file cannot be used (missing parts, a failed check, another format); one line."""


def _mac(key: bytes, header: bytes, payload: bytes) -> bytes:
    return hmac.new(key, MAGIC + header + payload, hashlib.sha256).hexdigest().encode()


def private_folder(folder: Path) -> None:
    """Create ``folder`` (and its parent) readable by this user only, 0700, if missing."""
    for f in (folder.parent, folder):
        if not f.is_dir():
            f.mkdir(mode=0o700, parents=True, exist_ok=True)


def check_private(path: Path, st: os.stat_result, what: str) -> None:
    """CheckpointError unless ``st`` (of ``path``) is this user's and no one else may write it."""
    if st.st_uid != os.getuid():
        raise CheckpointError(f"checkpoint {what} {path} is owned by another user (uid {st.st_uid}): not trusted")
    if st.st_mode & 0o022:
        raise CheckpointError(f"checkpoint {what} {path} is writable by other users (mode "
                              f"{stat.S_IMODE(st.st_mode):o}): not trusted")


def write(path: str | os.PathLike, state: dict[str, Any], *, key: bytes, header: dict[str, Any] | None = None) -> int:
    """Write ``state`` to ``path`` atomically (temporary file, fsync, rename), authenticated with ``key``;
    ``header`` (JSON) goes in the plain header, readable without the key. Returns the bytes written."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    head = json.dumps({**(header or {}), "format": FILE_FORMAT, "payload": len(payload)},
                      sort_keys=True).encode() + b"\n"
    mac = _mac(key, head, payload)
    private_folder(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)  # mode 0600
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(MAGIC + head + mac + b"\n")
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
    return len(MAGIC) + len(head) + len(mac) + 1 + len(payload)


def _open(path: Path) -> io.BufferedReader:
    # The file opened without following a link, checked (its folder too) against other users.
    check_private(path.parent, os.stat(path.parent), "folder")
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    fh = os.fdopen(fd, "rb")
    try:
        check_private(path, os.fstat(fd), "file")
    except CheckpointError:
        fh.close()
        raise
    return fh


def _header(fh: io.BufferedReader, path: Path) -> tuple[bytes, dict[str, Any]]:
    # The magic line and the plain header (its line, and the line parsed), of this format.
    magic = fh.read(len(MAGIC))
    if magic != MAGIC:
        if magic.startswith(b"WQE-CHECKPOINT "):
            raise CheckpointError(f"checkpoint {path} is of an older format (no HMAC): not trusted")
        raise CheckpointError(f"checkpoint {path} is not a wqe checkpoint (or its header is damaged)")
    line = fh.readline(MAX_HEADER)
    try:
        head = json.loads(line) if line.endswith(b"\n") else None
    except ValueError:
        head = None
    if not isinstance(head, dict) or head.get("format") != FILE_FORMAT or not isinstance(head.get("payload"), int):
        raise CheckpointError(f"checkpoint {path} is not a wqe checkpoint (or its header is damaged)")
    return line, head


def header(path: str | os.PathLike) -> dict[str, Any]:
    """The plain header of a checkpoint file (its run, identity and step), read without the key and trusted as
    little: nothing in it is authenticated until :func:`read` checks the file."""
    path = Path(path)
    with _open(path) as fh:
        return _header(fh, path)[1]


def read(path: str | os.PathLike, *, key: bytes, expect: dict[str, Any] | None = None) -> dict[str, Any]:
    """The state in ``path``; :class:`CheckpointError` if the file is another user's, its header differs from
    ``expect`` (another run: its payload is left unread), its HMAC under ``key`` does not match, or it does not
    load. Only a file whose HMAC matches is unpickled."""
    path = Path(path)
    try:
        with _open(path) as fh:
            line, head = _header(fh, path)
            for field, want in (expect or {}).items():
                if head.get(field) != want:
                    raise CheckpointError(f"checkpoint {path} belongs to another run configuration "
                                          f"(its {field} differs)")
            mac = fh.read(65)
            payload = fh.read(head["payload"] + 1)
    except OSError as err:
        raise CheckpointError(f"checkpoint {path} cannot be read: {err.strerror or err}") from None
    if len(mac) != 65 or mac[64:] != b"\n" or len(payload) != head["payload"] \
            or not hmac.compare_digest(mac[:64], _mac(key, line, payload)):
        raise CheckpointError(f"checkpoint {path} is corrupt or forged: its HMAC does not match "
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
    :meth:`save`, :meth:`remove`. ``key`` authenticates it; ``scope`` and ``run`` (its study's folder and its
    run id) go in its header, so a file of another run is refused unread."""

    def __init__(self, path: str | os.PathLike, label: str = "run", *, key: bytes, scope: str = "",
                 run: int | None = None) -> None:
        self.path, self.label, self.scope, self.run = Path(path), label, scope, run
        self._key = key

    def __repr__(self) -> str:  # never the key
        return f"RunCheckpoint({str(self.path)!r}, {self.label!r})"

    def load(self, identity: str | None = None) -> dict[str, Any] | None:
        """The saved state, or None if there is none; a corrupt, forged or untrusted file, or one of another run
        (``identity``, scope or run id differ), is reported as a warning and counts as none (a clean restart)."""
        if not self.path.exists():
            return None
        expect: dict[str, Any] = {"scope": self.scope, "run": self.run}
        if identity is not None:
            expect["identity"] = identity
        try:
            state = read(self.path, key=self._key, expect=expect)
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
        head = {"scope": self.scope, "run": self.run, "identity": state.get("identity"),
                "step": None if state.get("step") is None else int(state["step"])}
        return write(self.path, state, key=self._key, header=head)

    def remove(self) -> None:
        """Delete the file (the run is over), and any temporary file a killed write left; missing is fine."""
        self.path.unlink(missing_ok=True)
        for tmp in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            tmp.unlink(missing_ok=True)
