"""Output folders (``--out``): which may be written to, and paths inside them.

A command writes only into a folder that is missing, empty, or one that
d3dfacs wrote before (it holds the marker file :data:`MARKER`). Anything
else is refused, with or without ``--overwrite``: a folder of the user's
files is never replaced, nor are its files deleted.

Paths built from catalogue values (subject and folder names) go through
:func:`confined`: a tampered catalogue naming ``../../x`` or ``/etc`` is an
error, never a file outside the output root.

Every command writes all-or-nothing through :func:`staged_out` (a folder)
or :func:`staged_files` (a few files beside each other, ``synthesise``'s
OBJ + MTL + PNG): the output is built in a temporary sibling and renamed
into place only when complete, so a failed command leaves its target
exactly as it was and no temporary sibling behind.
"""
from __future__ import annotations

import contextlib
import glob
import json
import os
import re
import shutil
import socket
import uuid
from pathlib import Path
from typing import Iterator, Sequence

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


def _sibling(path: Path, kind: str) -> Path:
    """``NAME.<kind>-<12 hex>`` beside ``path``: the same file system, so
    renames are atomic, and a name that says what it is if a crash leaves it."""
    return path.with_name(f"{path.name}.{kind}-{uuid.uuid4().hex[:12]}")


def _swap(partial: Path, target: Path) -> None:
    """Rename the finished folder into place; an old one is moved aside first
    and deleted only once the new one is in (put back if that rename fails)."""
    if not target.exists():
        os.rename(partial, target)
        return
    old = _sibling(target, "old")
    os.rename(target, old)
    try:
        os.rename(partial, target)
    except BaseException:
        os.rename(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)


#: Beside a ``NAME.partial-*`` folder while it is being filled
#: (``NAME.partial-*.owner``): who fills it (``{"host", "pid"}``), so that a
#: later run can tell a killed run's leftover from a live one's. A sibling,
#: not a file inside: the folder stays empty for what is written into it (a
#: store's ``create`` wants an empty folder). Deleted when the write ends.
OWNER_SUFFIX = ".owner"


def _owner_file(partial: Path) -> Path:
    return partial.with_name(partial.name + OWNER_SUFFIX)


def remove_stale_partials(target: Path) -> list[Path]:
    """Delete ``TARGET.partial-<12 hex>`` siblings left by a killed run of
    ours: those whose owner file (:data:`OWNER_SUFFIX`) names a process on
    this host that is gone. A live run's, another host's, and folders without the file (not
    known to be ours) are left alone. Returns what was deleted."""
    removed = []
    for candidate in target.parent.glob(f"{glob.escape(target.name)}.partial-*"):
        if not re.fullmatch(r"\.partial-[0-9a-f]{12}", candidate.name[len(target.name):]):
            continue
        try:
            owner = json.loads(_owner_file(candidate).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(owner, dict) and owner.get("host") == socket.gethostname() \
                and isinstance(owner.get("pid"), int) and not _alive(owner["pid"]):
            shutil.rmtree(candidate, ignore_errors=True)
            with contextlib.suppress(FileNotFoundError):
                _owner_file(candidate).unlink()
            removed.append(candidate)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def staged_out(path: "str | os.PathLike", *, overwrite: bool = False,
               option: str = "--out") -> Iterator[Path]:
    """Write a folder all-or-nothing: yield an empty temporary sibling to fill.

    On a clean exit the sibling gets the marker and replaces ``path``; on
    any exception (Ctrl-C included) it is deleted and ``path`` is left
    exactly as it was. ``path`` is checked (:func:`check_out`) on entry and
    again just before the swap, so files that appeared meanwhile are not
    deleted either.

    Raises
    ------
    OutFolderError
        See :func:`check_out`.
    """
    target = check_out(path, overwrite=overwrite, option=option)
    remove_stale_partials(target)
    partial = _sibling(target, "partial")
    owner = _owner_file(partial)
    owner.write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid()}))
    partial.mkdir()
    try:
        yield partial
        mark(partial)
        check_out(target, overwrite=overwrite, option=option)
        _swap(partial, target)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    finally:
        with contextlib.suppress(FileNotFoundError):
            owner.unlink()


def check_files(paths: "Sequence[str | os.PathLike]", *, overwrite: bool = False,
                option: str = "--out") -> list[Path]:
    """The absolute ``paths`` if d3dfacs may write them, else raise.

    For outputs that are files beside the user's own (an OBJ and its
    sidecars): none may be a folder, their folder must exist, and without
    ``overwrite`` none may exist.

    Raises
    ------
    OutFolderError
    """
    paths = [Path(os.fspath(p)).absolute() for p in paths]
    for path in paths:
        if not path.parent.is_dir():
            raise OutFolderError(f"{option} {path}: its folder {path.parent} does not exist")
        if path.is_dir():
            raise OutFolderError(f"{option} {path}: is a folder, not a file")
        if path.exists() and not overwrite:
            raise OutFolderError(f"{option} {path}: already exists; pass --overwrite to "
                                 "replace it")
    return paths


@contextlib.contextmanager
def staged_files(paths: "Sequence[str | os.PathLike]", *, overwrite: bool = False,
                 option: str = "--out") -> Iterator[list[Path]]:
    """Write files all-or-nothing: yield temporary paths to write instead.

    The temporary files keep the paths' names (so an OBJ's ``mtllib`` and
    an MTL's ``map_Kd`` hold) in a sibling folder of the first path; on a
    clean exit each is renamed onto its path (no other file there is
    touched), on any exception they are deleted and nothing is replaced.
    The paths must share one folder and have distinct names.

    Raises
    ------
    OutFolderError
        See :func:`check_files`.
    """
    targets = check_files(paths, overwrite=overwrite, option=option)
    if len({t.parent for t in targets}) != 1 or len({t.name for t in targets}) != len(targets):
        raise OutFolderError(f"{option} {targets[0]}: its files "
                             f"({', '.join(t.name for t in targets)}) must be distinct names "
                             "in one folder")
    folder = _sibling(targets[0], "partial")
    folder.mkdir()
    try:
        staged = [folder / t.name for t in targets]  # same names: sidecar references hold
        yield staged
        check_files(targets, overwrite=overwrite, option=option)
        for temporary, target in zip(staged, targets):
            os.replace(temporary, target)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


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
