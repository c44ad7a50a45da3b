"""Where the files shipped beside the code live: the repository's top-level folders in a clone (or an
editable install), else the wheel's data-only packages ``wqe.assets.<name>`` (pyproject.toml maps them)."""

from __future__ import annotations

import importlib
from pathlib import Path


def shipped_folders(name: str) -> list[Path]:
    """Candidate folders for the shipped ``name`` (``web`` or ``studies``), the repository's first."""
    folders = [Path(__file__).resolve().parents[2] / name]
    try:  # a namespace package (data only, no __init__): its folder is its one path entry
        folders.append(Path(next(iter(importlib.import_module(f"wqe.assets.{name}").__path__))))
    except ModuleNotFoundError:
        pass
    return folders
