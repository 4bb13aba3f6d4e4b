"""Output folders (``--out``): which may be written to, and paths inside them.

A command writes only into a folder that is missing, empty, or one that
d3dfacs wrote before (it holds the marker file :data:`MARKER`). Anything
else is refused, with or without ``--overwrite``: a folder of the user's
files is never replaced, nor are its files deleted.

Paths built from catalogue values (subject and folder names) go through
:func:`confined`: a tampered catalogue naming ``../../x`` or ``/etc`` is an
error, never a file outside the output root.
"""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import ParameterError, StoreError

MARKER = ".d3dfacs-output"


class OutFolderError(ParameterError, StoreError):
    """An ``--out`` folder d3dfacs may not write to."""
MARKER_TEXT = "This folder was written by d3dfacs; d3dfacs may replace it.\n"


def is_ours(path: "str | os.PathLike") -> bool:
    """Whether ``path`` is a folder d3dfacs wrote (it holds the marker)."""
    return (Path(path) / MARKER).is_file()


def check_out(path: "str | os.PathLike", *, overwrite: bool = True,
              option: str = "--out") -> Path:
    """The absolute ``--out`` folder if d3dfacs may write there, else raise.

    Parameters
    ----------
    path : path-like
    overwrite : bool
        Whether an earlier d3dfacs output there may be replaced (commands
        with an ``--overwrite`` flag pass it; without it such a folder is
        refused too).
    option : str
        The flag's name, for the message.

    Raises
    ------
    OutFolderError
        (a ``ParameterError``) ``path`` is a file, a folder holding files d3dfacs did not write,
        or (without ``overwrite``) an earlier d3dfacs output; or its parent
        folder does not exist.
    """
    path = Path(os.fspath(path)).absolute()
    if not path.exists():
        if not path.parent.is_dir():
            raise OutFolderError(f"{option} {path}: its parent folder {path.parent} does not exist")
        return path
    if not path.is_dir():
        raise OutFolderError(f"{option} {path}: exists and is not a folder")
    if not any(path.iterdir()):
        return path
    if not is_ours(path):
        raise OutFolderError(f"{option} {path}: holds files d3dfacs did not write (no {MARKER}); "
                             "refusing to write there, --overwrite included: choose a new or "
                             "empty folder")
    if not overwrite:
        raise OutFolderError(f"{option} {path}: already exists; pass --overwrite to replace it")
    return path


def mark(path: "str | os.PathLike") -> None:
    """Write the marker into a folder d3dfacs is writing."""
    Path(path).mkdir(parents=True, exist_ok=True)
    (Path(path) / MARKER).write_text(MARKER_TEXT)


def confined(root: "str | os.PathLike", *parts, what: str = "catalogue value") -> str:
    """``root/part/...`` where each part is one plain path component.

    Raises
    ------
    StoreError
        A part that is empty, ``.`` or ``..``, holds a separator (``/``,
        ``\\``) or a NUL, or is absolute (``C:``).
    """
    for part in parts:
        text = str(part)
        if (text in ("", ".", "..") or "/" in text or "\\" in text or "\x00" in text
                or (len(text) > 1 and text[1] == ":") or os.path.isabs(text)):
            raise StoreError(f"{what} {text!r} is not a plain file or folder name "
                             f"('..', separators and absolute parts are refused); "
                             f"nothing is written outside {root}")
    return os.path.join(os.fspath(root), *(str(p) for p in parts))
