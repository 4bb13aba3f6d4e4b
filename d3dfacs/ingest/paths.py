"""Paths in a RAW tree, for reading it safely and reporting it readably.

Nothing outside the RAW folder is ever read (a symlink, ``..`` or an
absolute path out of it is reported instead), and a file name that is not
UTF-8 is reported with its bad bytes escaped.
"""
from __future__ import annotations

import os
from pathlib import Path


def _relative(path: str | None, raw: str) -> str | None:
    if path is None:
        return None
    try:
        return Path(path).resolve().relative_to(Path(raw).resolve()).as_posix()
    except ValueError:
        return str(path)


def printable_name(path: "str | os.PathLike") -> str | None:
    """``None`` if a file name is valid UTF-8, else the name with its
    undecodable bytes escaped (``\\xff``), for reporting."""
    text = os.fspath(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return os.fsencode(text).decode("utf-8", "backslashreplace")
    return None


def _unsafe_name(name: str) -> str | None:
    """Why a subject or sequence folder name cannot be a catalogue name
    (a backslash, a control character such as a newline), or None."""
    bad = sorted({c for c in name if c == "\\" or ord(c) < 32 or ord(c) == 127})
    if not bad:
        return None
    shown = ", ".join(repr(c) for c in bad)
    return (f"folder name holds {shown}: names become file names in exports and must be "
            "plain (no backslash or control characters); skipped, rename it to ingest it")


def escapes(path: Path, raw: Path) -> Path | None:
    """Where ``path`` really is, if that is outside the RAW tree ``raw``
    (through a symlink, ``..`` or an absolute path), else ``None``."""
    try:
        real = Path(os.path.realpath(path))
        real.relative_to(os.path.realpath(raw))
    except ValueError:
        return real
    return None
