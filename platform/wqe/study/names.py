"""The names a study stores (its own, its groups', its envs'): each within its column's length, none with control
characters, so that a bad name is a one-line error at creation, not a driver error (PostgreSQL refuses an
over-long value and a NUL) or a name that prints as another (bidirectional overrides)."""

from __future__ import annotations

import unicodedata

from wqe.store.models import Ensemble, Study

#: The longest names the tables hold.
STUDY_NAME_MAX: int = Study.__table__.c.name.type.length
GROUP_NAME_MAX: int = Ensemble.__table__.c.group_name.type.length
ENV_NAME_MAX: int = Ensemble.__table__.c.env.type.length
#: Characters that reorder the text around them: a name holding one can print as another name.
BIDI_CONTROLS = frozenset("\u061c\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")


def bad_character(text: str) -> str | None:
    """The first control character (or bidirectional control) in ``text``, or None."""
    return next((c for c in text if unicodedata.category(c) == "Cc" or c in BIDI_CONTROLS), None)


def name_problem(name: str, limit: int) -> str | None:
    """What is wrong with ``name`` as a stored name of at most ``limit`` characters, or None."""
    if not name:
        return "it is empty"
    if len(name) > limit:
        return f"{len(name)} characters, at most {limit} allowed"
    c = bad_character(name)
    return None if c is None else f"control character {c!r} (U+{ord(c):04X}) not allowed"


def study_name_problem(name: str) -> str | None:
    """What is wrong with ``name`` as a study name (1-200 characters, no '/', not '.' or '..', no control
    characters), or None."""
    if name in (".", ".."):
        return "'.' and '..' are not names"
    if "/" in name:  # a tuning study's Optuna studies are named study/tuner/seed-k
        return "'/' not allowed"
    return name_problem(name, STUDY_NAME_MAX)


def nul_field(data: object, where: str = "") -> str | None:
    """The dotted path of the first string (or key) holding a NUL character in nested ``data``, or None."""
    if isinstance(data, str):
        return where or "(value)" if "\x00" in data else None
    if isinstance(data, dict):
        for k, v in data.items():
            path = f"{where}.{k}" if where else str(k)
            if "\x00" in str(k):
                return path
            found = nul_field(v, path)
            if found:
                return found
    if isinstance(data, (list, tuple)):
        for i, v in enumerate(data):
            found = nul_field(v, f"{where}[{i}]")
            if found:
                return found
    return None
